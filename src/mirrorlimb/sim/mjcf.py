"""The MuJoCo model of a :class:`~mirrorlimb.robots.Robot` in its scene (the MJCF builder).

:func:`build_mjmodel` turns the robot's URDF (locked joints fixed, meshes decimated) and its
scene fragment (floor, light, table, objects, cameras) into one compiled ``MjModel``, with a
position actuator on every controlled joint and a site at every extra frame, named as in
Pinocchio. Built once per Robot and cached on it (thread-safe).
"""

from __future__ import annotations

import threading
import time
import weakref
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64, matrix_from_rpy, xyzw_from_matrix
from mirrorlimb.robots.definition import CONES
from mirrorlimb.robots.model import Robot, lock_in_urdf

# Collision classes (contype bit of each class; conaffinity = the classes it touches).
COL_STATIC = 1  # floor, table, pedestal
COL_OBJECT = 2  # free objects in the scene
COL_TORSO = 4  # robot geoms that are not on an arm (pelvis, torso, legs, panda base)
COL_ARM = 8  # arm and hand geoms
GROUP_VISUAL = 2
GROUP_COLLISION = 3


def mujoco_urdf(robot: Robot) -> str:
    """The URDF rewritten for MuJoCo: absolute (possibly decimated) mesh paths, locked joints
    fixed, and a ``<mujoco><compiler>`` element that keeps every link as a body."""
    from mirrorlimb.robots.meshes import MeshCache

    root = ET.fromstring(robot.urdf_text)
    cfg = robot.sim_cfg
    cache = MeshCache(Path(cfg.mesh_cache_dir) if cfg.mesh_cache_dir else None)
    for mesh in root.iter("mesh"):
        fname = mesh.get("filename", "")
        if fname.startswith("package://"):
            fname = str(robot.share_dir / fname[len("package://") :])
        for old, new in robot.definition.mesh_replace:
            fname = fname.replace(old, new)
        path = Path(fname)
        if not path.is_file():
            raise RobotError(f"robot {robot.name}: mesh {path.name} not found ({path})")
        if cfg.decimate_meshes:
            path = cache.decimated(path, cfg.decimate_faces)
        mesh.set("filename", str(path))
    robot.mesh_stats = {
        "hits": cache.hits,
        "misses": cache.misses,
        "passthrough": cache.passthrough,
    }
    joints = {j.get("name"): j for j in root.iter("joint")}
    for jname in robot.definition.lock_joints:
        lock_in_urdf(root, joints[jname], robot.definition.lock_q_rad.get(jname, 0.0))
    for stale in root.findall("mujoco"):
        root.remove(stale)
    mj = ET.Element("mujoco")
    ET.SubElement(mj, "compiler", fusestatic="false", discardvisual="false", strippath="false")
    root.insert(0, mj)
    return ET.tostring(root, encoding="unicode")


def build_mjspec(robot: Robot) -> mujoco.MjSpec:
    """The MuJoCo spec of robot + scene (uncompiled; see :meth:`build_mjmodel`)."""
    d = robot.definition
    spec = mujoco.MjSpec.from_string(mujoco_urdf(robot))
    spec.modelname = robot.name
    spec.option.timestep = d.physics_dt_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = CONES[d.physics.cone]
    spec.option.impratio = d.physics.impratio
    spec.option.noslip_iterations = d.physics.noslip_iterations
    if robot.sim_cfg.sleep:
        # resting objects drop out of collision and the solver until something touches
        # them (a large part of a step; docs/recording.md has the figures); actuated trees, the
        # robot's, never sleep
        spec.option.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    spec.compiler.autolimits = True
    root_body = spec.worldbody.first_body()
    root_body.pos = d.base_pos_m
    root_body.quat = _wxyz(matrix_from_rpy(d.base_rpy_rad))

    arm_links = robot.arm_links()
    self_col = robot.sim_cfg.arm_self_collision
    arm_aff = COL_STATIC | COL_OBJECT | ((COL_ARM | COL_TORSO) if self_col else 0)
    torso_aff = COL_OBJECT | (COL_ARM if self_col else 0)
    for geom in spec.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            geom.group = GROUP_VISUAL
            continue
        geom.group = GROUP_COLLISION
        if geom.parent.name in arm_links:
            geom.contype, geom.conaffinity = COL_ARM, arm_aff
        else:
            geom.contype, geom.conaffinity = COL_TORSO, torso_aff

    # Gravity compensation on the robot's bodies, as the real robots' joint controllers
    # do: without it the position actuators sag by several millimetres under the arm's
    # weight and the wrist misses its target. Scene objects keep their weight.
    for body in spec.bodies:
        if body.name and body.name != "world":
            body.gravcomp = 1.0

    groups = {j: g for g in d.actuators for j in g.joints}
    lo, hi = robot.q_lower_rad, robot.q_upper_rad
    for i, jname in enumerate(robot.joint_names):
        g = groups[jname]
        joint = spec.joint(jname)
        if joint is None:
            raise RobotError(f"robot {robot.name}: joint {jname} missing in the MuJoCo model")
        joint.armature = g.armature
        joint.frictionloss = g.frictionloss
        joint.damping = [g.damping, 0.0, 0.0]
        joint.range = [lo[i], hi[i]]
        act = spec.add_actuator()
        act.name = jname
        act.target = jname
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=g.kp, kv=g.kv)
        act.ctrlrange = [lo[i], hi[i]]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        effort = g.forcerange or robot.urdf_info.effort.get(jname, 0.0)
        if effort > 0:
            act.forcerange = [-effort, effort]
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    _set_hand_contact(robot, spec)
    for fd in d.frames:
        body = spec.body(fd.parent)
        if body is None:
            raise RobotError(f"robot {robot.name}: frame {fd.name}: no body {fd.parent!r}")
        body.add_site(
            name=fd.name,
            pos=fd.pos_m,
            quat=_wxyz(matrix_from_rpy(fd.rpy_rad)),
            size=[0.005, 0.005, 0.005],
            rgba=[1, 0.2, 0.2, 1],
            group=4,
        )
    for cam in d.cameras:
        body = spec.worldbody if cam.body == "world" else spec.body(cam.body)
        x, y = cam.xyaxes[:3], cam.xyaxes[3:]
        x = x / np.linalg.norm(x)
        y = y - x * float(x @ y)
        y = y / np.linalg.norm(y)
        R = np.column_stack([x, y, np.cross(x, y)])
        body.add_camera(name=cam.name, pos=cam.pos_m, quat=_wxyz(R), fovy=cam.fovy_deg)
    _add_scene(robot, spec)
    return spec


def _set_hand_contact(robot: Robot, spec: mujoco.MjSpec) -> None:
    """The robot.toml ``[hand_contact]`` properties on every collision geom of the hands."""
    c = robot.definition.hand_contact
    links = robot.hand_links()
    for geom in spec.geoms:
        if geom.group != GROUP_COLLISION or geom.parent.name not in links:
            continue
        if c.friction is not None:
            geom.friction = c.friction
        if c.condim is not None:
            geom.condim = c.condim
        if c.solref is not None:
            geom.solref = c.solref
        if c.solimp is not None:
            geom.solimp = c.solimp
        if c.margin is not None:
            geom.margin = c.margin


def _add_scene(robot: Robot, spec: mujoco.MjSpec) -> None:
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.quality.shadowsize = 0
    tex = spec.add_texture(
        name="mirrorlimb_grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.25, 0.28, 0.3],
        rgb2=[0.35, 0.38, 0.4],
        width=256,
        height=256,
    )
    mat = spec.add_material(name="mirrorlimb_floor", texrepeat=[8, 8], reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[5, 5, 0.05],
        material="mirrorlimb_floor",
        contype=COL_STATIC,
        conaffinity=COL_OBJECT | COL_ARM,
        group=0,
    )
    spec.worldbody.add_light(
        name="sun", pos=[0.5, 0, 3.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False
    )
    if not robot.definition.scene:
        return
    path = robot.definition.folder / robot.definition.scene
    try:
        scene = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # mujoco raises ValueError with the parser message
        raise RobotError(f"robot {robot.name}: scene {path.name}: {exc}") from exc
    for geom in scene.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            continue
        body = geom.parent
        free = body.name != "world" and any(
            j.type == mujoco.mjtJoint.mjJNT_FREE for j in body.joints
        )
        if free:
            geom.contype, geom.conaffinity = (
                COL_OBJECT,
                COL_STATIC | COL_OBJECT | COL_TORSO | COL_ARM,
            )
        else:
            geom.contype, geom.conaffinity = COL_STATIC, COL_OBJECT | COL_ARM
    unsupported = [
        kind
        for kind in (
            "actuators",
            "sensors",
            "tendons",
            "equalities",
            "keys",
            "pairs",
            "excludes",
        )
        if len(getattr(scene, kind))
    ]
    if unsupported:
        raise RobotError(
            f"robot {robot.name}: scene {path.name} has {', '.join(unsupported)}; a scene "
            "fragment holds bodies, geoms, joints, sites, cameras, lights and assets only"
        )
    # Attached under a temporary prefix (an empty one makes MuJoCo warn and write a log
    # file), then the prefix is taken off again so objects keep the names written.
    spec.attach(scene, prefix=_SCENE_PREFIX, frame=spec.worldbody.add_frame())
    for kind in ("bodies", "geoms", "joints", "sites", "cameras", "lights", "materials",
                 "textures", "meshes", "hfields"):  # fmt: skip
        for el in getattr(spec, kind):
            el.name = _unprefix(el.name)
    for geom in spec.geoms:
        geom.material = _unprefix(geom.material)
        geom.meshname = _unprefix(geom.meshname)
        geom.hfieldname = _unprefix(geom.hfieldname)
    for site in spec.sites:
        site.material = _unprefix(site.material)
    for mat in spec.materials:
        mat.textures = [_unprefix(t) for t in mat.textures]


_MODELS: weakref.WeakKeyDictionary[Robot, mujoco.MjModel] = weakref.WeakKeyDictionary()
_MODELS_LOCK = threading.Lock()


def build_mjmodel(robot: Robot) -> mujoco.MjModel:
    """The compiled MuJoCo model of ``robot``: built once per Robot, then the same object
    (thread-safe). Sets ``robot.mesh_stats`` and ``robot.mj_compile_s``."""
    with _MODELS_LOCK:
        model = _MODELS.get(robot)
        if model is None:
            t0 = time.perf_counter()
            try:
                model = build_mjspec(robot).compile()
            except Exception as exc:
                raise RobotError(f"robot {robot.name}: MuJoCo compile failed: {exc}") from exc
            robot.mj_compile_s = time.perf_counter() - t0
            _MODELS[robot] = model
        return model


_SCENE_PREFIX = "mirrorlimb_scene__"


def _unprefix(name: str) -> str:
    return name[len(_SCENE_PREFIX) :] if name.startswith(_SCENE_PREFIX) else name


def _wxyz(R: F64) -> F64:
    q = xyzw_from_matrix(R)
    return np.array([q[3], q[0], q[1], q[2]])
