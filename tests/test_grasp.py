"""Grasps that hold: scripted pick, lift, carry and hold of the scene objects in the real Sim.

For each robot and object the arm is driven with :class:`~mirrorlimb.control.ik.ArmIK` (commands
through :class:`~mirrorlimb.sim.simulation.Sim` at 100 Hz) from home to a pre-grasp and a grasp
pose, the hand closes (Dex3: the trigger synergy, or fingertip retargeting of a synthetic human
hand closing; Panda: the gripper), then the arm lifts the object 10 cm, carries it 15 cm
sideways at 0.3 m/s and holds it still for 5 s. Everything is judged from MuJoCo's state: slip
of the object in the grasp (palm) frame, hand-object penetration, object speed and kinetic
energy.

Where the object stands is a parameter: ``"scene"`` takes the layout of the robot's scene.xml as
it is; ``"hand"`` puts the object where the hand reaches from home (one approach step away) and
raises or lowers the table under it, for layouts the arm cannot reach yet (the G1's table).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from mirrorlimb.config import IkConfig, RetargetConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.control.retarget import DexRetargeter, GripperMapper
from mirrorlimb.geometry import F64, matrix_from_xyzw, xyzw_from_matrix
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.sim.mjcf import build_mjmodel
from mirrorlimb.sim.simulation import Sim
from mirrorlimb.synthetic import hand as synthetic_hand

CONTROL_DT_S = 0.01  # IK and hand commands at 100 Hz
LIFT_M = 0.10
CARRY_M = 0.15
CARRY_SPEED_M_S = 0.3
HOLD_S = 5.0
SLIP_MAX_M = 0.01
PENETRATION_MAX_M = 0.002
SPEED_MAX_M_S = 1.0  # the hand never moves faster than 0.3 m/s
OBJECTS = ("can", "box", "plate")

# The operator's hand for the retargeted grasp: open with the thumb spread wide (as a hand opens
# for a can), then closing to a fist, i.e. squeezing harder than just touching the can.
HUMAN_PRESHAPE = synthetic_hand.HandShape(
    np.array([[0.3, 0.2, 0.2]] + [[0.0, 0.0, 0.0]] * 4), thumb_abduction_rad=1.3, spread_rad=0.1
)
HUMAN_SQUEEZE = synthetic_hand.PRESETS["fist"]


@dataclass(frozen=True)
class GraspCase:
    """One scripted grasp.

    ``closing`` is ``"synergy"`` (trigger closure 0 -> 1), ``"retarget"`` (a synthetic human
    hand closing, retargeted by :class:`DexRetargeter`) or ``"gripper"``. ``obj_in_grasp_m`` is
    the object's centre in the grasp frame (G1 ``*_ee`` levelled, Panda ``right_tcp``) at the
    grasp pose; ``approach_m`` is the pre-grasp's offset from the grasp pose in that frame;
    ``carry_dir`` the world direction of the sideways move; ``spot`` where the object stands
    (``"scene"`` or ``"hand"``, see the module docstring).
    """

    robot: str
    side: str
    obj: str
    closing: str
    obj_in_grasp_m: tuple[float, float, float]
    approach_m: tuple[float, float, float]
    carry_dir: tuple[float, float, float]
    spot: str

    @property
    def id(self) -> str:
        return f"{self.robot}-{self.obj}-{self.closing}"


# G1 right hand: the palm's grasp side is its +Y; the can sits against the palm, between the
# thumb (at the proximal end) and the curling index and middle fingers, and the hand comes in
# sideways along the palm normal. Panda: from above, the fingertips 2.5 cm below the top.
G1_CAN = (0.10, 0.045, -0.01)
G1_BOX = (0.10, 0.04, -0.01)
G1_APPROACH = (0.0, -0.07, 0.0)
G1_CARRY = (0.0, -1.0, 0.0)  # outwards, away from the other hand
G1_BOX_LEFT = (0.10, -0.04, -0.01)
G1_APPROACH_LEFT = (0.0, 0.07, 0.0)
G1_CARRY_LEFT = (0.0, 1.0, 0.0)
CASES = [
    GraspCase("g1_dex", "right", "can", "synergy", G1_CAN, G1_APPROACH, G1_CARRY, "scene"),
    GraspCase("g1_dex", "right", "can", "retarget", G1_CAN, G1_APPROACH, G1_CARRY, "scene"),
    # the box stands on the left: the left hand, mirrored
    GraspCase(
        "g1_dex", "left", "box", "synergy", G1_BOX_LEFT, G1_APPROACH_LEFT, G1_CARRY_LEFT, "scene"
    ),
    GraspCase("panda", "right", "can", "gripper", (0, 0, 0.025), (0, 0, -0.1), (0, 1, 0), "scene"),
    GraspCase("panda", "right", "box", "gripper", (0, 0, 0.01), (0, 0, -0.1), (0, -1, 0), "scene"),
]


@dataclass(frozen=True)
class GraspOutcome:
    """What the simulated state showed (m, m/s, J), "after close" = from grasp-close on."""

    lift_m: float  # object height gained from grasp-close to the end
    slip_m: float  # |object in the grasp frame at the end - at grasp-close|
    slip_max_m: float  # the largest such change at any time after close
    penetration_m: float  # max -dist over hand-object contacts after close
    speed_max_m_s: float  # object speed, max after close
    energy_max_j: float  # object kinetic energy, max after close
    contacts_at_end: int  # hand-object contacts at the end
    finite: bool  # qpos stayed finite throughout
    obj_at_close_m: F64  # object centre in the grasp frame at grasp-close
    obj_at_end_m: F64


def _body_id(m: mujoco.MjModel, name: str) -> int:
    bid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))
    assert bid >= 0, name
    return bid


def _hand_bodies(m: mujoco.MjModel, root: int) -> set[int]:
    """``root`` and every body below it (the hand: palm and fingers)."""
    out = {root}
    for b in range(m.nbody):
        cur = b
        while cur > 0:
            if cur == root:
                out.add(b)
                break
            cur = int(m.body_parentid[cur])
    return out


class GraspRig:
    """One robot's Sim and ArmIK, reused by every grasp on that robot."""

    def __init__(self, robot: Robot, model: mujoco.MjModel) -> None:
        self.robot = robot
        self.model = model
        self.sim = Sim(robot, model)
        self.ik = ArmIK(robot.pin_model, robot.arms, IkConfig())
        self.table_body = _body_id(model, "table")
        self.table_pos0 = model.body_pos[self.table_body].copy()

    def _joint_qadr(self, obj: str) -> int:
        jid = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, obj))
        assert jid >= 0, f"no free joint {obj!r} in the scene"
        return int(self.model.jnt_qposadr[jid])

    def scene_position(self, obj: str) -> F64:
        """Where the scene fragment puts ``obj`` (its centre), m (3,)."""
        adr = self._joint_qadr(obj)
        pos: F64 = self.model.qpos0[adr : adr + 3].copy()
        return pos

    def half_height(self, obj: str) -> float:
        gid = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, obj))
        size = self.model.geom_size[gid]
        cylinder = self.model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CYLINDER
        return float(size[1] if cylinder else size[2])

    def place(self, obj: str, pos_m: F64 | None, q_rad: F64) -> None:
        """Reset the world with the robot at ``q_rad``. With ``pos_m`` (``obj``'s centre, m),
        raise or lower the table so that ``obj`` stands on it there, and put the other objects
        on the floor out of the way; without, keep the scene's layout."""
        m, s = self.model, self.sim
        m.body_pos[self.table_body] = self.table_pos0
        s.reset(q_rad)
        if pos_m is None:
            return
        top = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top"))
        top_z = s.data.geom_xpos[top][2] + m.geom_size[top][2]
        m.body_pos[self.table_body][2] += pos_m[2] - self.half_height(obj) - top_z
        s.reset(q_rad)
        for k, name in enumerate(OBJECTS):
            adr = self._joint_qadr(name)
            s.data.qpos[adr : adr + 3] = pos_m if name == obj else [-1.5, -0.5 + 0.5 * k, 0.1]
        mujoco.mj_forward(m, s.data)


def _grasp_frame(robot: Robot, side: str) -> str:
    hand = robot.hand(side)
    return "right_tcp" if hand is not None and hand.kind == "gripper" else f"{side}_ee"


def run_grasp(
    rig: GraspRig,
    case: GraspCase,
    obj_pos_m: F64 | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> GraspOutcome:
    """Run one scripted grasp; ``obj_pos_m`` overrides where the object stands (its centre).

    ``on_phase(name)`` is called at the end of each phase (for diagnostics, e.g. renders).
    """
    r, s, m = rig.robot, rig.sim, rig.model
    arm = r.arm(case.side)
    hand = r.hand(case.side)
    assert hand is not None
    arm_idx = r.indices(arm.joint_names)
    hand_idx = r.indices(hand.joint_names)
    grasp_frame = _grasp_frame(r, case.side)

    # The grasp pose: the hand's home position, level (fingers forward, palm normal
    # horizontal) for the Dex3; straight down for the gripper.
    s.reset()
    p_home, q_home = s.site_pose(grasp_frame)
    R_home = matrix_from_xyzw(q_home)
    if hand.kind == "fingertips":
        x = R_home[:, 0].copy()
        x[2] = 0.0
        x /= np.linalg.norm(x)
        R_grasp = np.column_stack([x, np.cross([0.0, 0.0, 1.0], x), [0.0, 0.0, 1.0]])
    else:
        R_grasp = R_home
    obj_in_grasp = np.asarray(case.obj_in_grasp_m, dtype=np.float64)
    approach = R_grasp @ np.asarray(case.approach_m, dtype=np.float64)
    fit_table: F64 | None
    if obj_pos_m is not None:
        obj_world = fit_table = np.asarray(obj_pos_m, dtype=np.float64)
    elif case.spot == "scene":
        obj_world, fit_table = rig.scene_position(case.obj), None
    else:  # the pre-grasp is the home position, the grasp one approach step further
        obj_world = fit_table = p_home - approach + R_grasp @ obj_in_grasp
    p_grasp = obj_world - R_grasp @ obj_in_grasp
    mapper: Callable[[float], F64]
    if case.closing == "retarget":
        rt = DexRetargeter(r.pin_model, hand, RetargetConfig())
        open_pos, _ = synthetic_hand.hand_joints(case.side, synthetic_hand.PRESETS["open"])
        rt.calibrate(open_pos)

        def mapper(c: float) -> F64:
            shape = synthetic_hand.interpolate(HUMAN_PRESHAPE, HUMAN_SQUEEZE, c)
            pos, quat = synthetic_hand.hand_joints(case.side, shape)
            q: F64 = rt.step(pos, quat).q_rad
            return q
    elif case.closing == "synergy":
        syn = DexRetargeter(r.pin_model, hand, RetargetConfig())
        mapper = syn.closure
    else:
        gm = GripperMapper(r.pin_model, hand, RetargetConfig())
        mapper = gm.closure

    q_cmd = r.q_home_rad.copy()
    for _ in range(5):  # the operator's hand is open before the approach
        q_cmd[hand_idx] = mapper(0.0)
    rig.place(case.obj, fit_table, q_cmd)
    obj_body = _body_id(m, case.obj)
    obj_geom = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, case.obj))
    dadr = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, case.obj)]
    sid = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, grasp_frame))
    hand_bodies = _hand_bodies(m, int(m.site_bodyid[sid]))

    # Frame offset between the IK's end-effector frame and the grasp frame (fixed).
    p_ee, q_ee = s.ee_pose(case.side)
    R_ee = matrix_from_xyzw(q_ee)
    R_grasp_ee = R_home.T @ R_ee
    p_grasp_ee = R_home.T @ (p_ee - p_home)

    def ee_target(p_g: F64) -> ArmTarget:
        R = R_grasp @ R_grasp_ee
        return ArmTarget(p_g + R_grasp @ p_grasp_ee, xyzw_from_matrix(R))

    steps = max(1, round(CONTROL_DT_S / r.physics_dt_s))

    stats = {"pen": 0.0, "speed": 0.0, "energy": 0.0, "slip_max": 0.0}
    ref: dict[str, F64] = {}
    finite = True

    def obj_in_palm() -> F64:
        R = s.data.site_xmat[sid].reshape(3, 3)
        return R.T @ (s.data.xpos[obj_body] - s.data.site_xpos[sid])

    def tick(p_g: F64, closure: float) -> None:
        nonlocal finite
        res = rig.ik.solve(q_cmd, {case.side: ee_target(p_g)})
        q_cmd[arm_idx] = res.q_rad[arm_idx]
        q_cmd[hand_idx] = mapper(closure)
        s.set_command(q_cmd)
        for _ in range(steps):
            s.step(1)
            if "close" in ref:
                measure()
        finite = finite and bool(np.all(np.isfinite(s.data.qpos)))

    def measure() -> None:
        d = s.data
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if (c.geom1 == obj_geom and b2 in hand_bodies) or (
                c.geom2 == obj_geom and b1 in hand_bodies
            ):
                stats["pen"] = max(stats["pen"], -float(c.dist))
        v = d.qvel[dadr : dadr + 3]
        w = d.qvel[dadr + 3 : dadr + 6]
        stats["speed"] = max(stats["speed"], float(np.linalg.norm(v)))
        ke = 0.5 * m.body_mass[obj_body] * float(v @ v) + 0.5 * float(
            w @ (m.body_inertia[obj_body] * w)
        )
        stats["energy"] = max(stats["energy"], ke)
        stats["slip_max"] = max(
            stats["slip_max"], float(np.linalg.norm(obj_in_palm() - ref["close"]))
        )

    def move(p_from: F64, p_to: F64, speed_m_s: float, closure: float) -> None:
        dist = float(np.linalg.norm(p_to - p_from))
        n = max(1, math.ceil(dist / speed_m_s / CONTROL_DT_S))
        for k in range(1, n + 1):
            tick(p_from + (p_to - p_from) * (k / n), closure)

    def hold(p_g: F64, seconds: float, closure: float) -> None:
        for _ in range(round(seconds / CONTROL_DT_S)):
            tick(p_g, closure)

    def phase(name: str) -> None:
        if on_phase is not None:
            on_phase(name)

    p_pre = p_grasp + approach
    hold(p_home, 0.2, 0.0)
    move(p_home, p_pre, 0.3, 0.0)
    hold(p_pre, 0.2, 0.0)
    phase("pre-grasp")
    move(p_pre, p_grasp, 0.1, 0.0)
    hold(p_grasp, 0.2, 0.0)
    phase("grasp")
    for k in range(1, 51):  # close over 0.5 s
        tick(p_grasp, k / 50)
    hold(p_grasp, 0.3, 1.0)
    phase("closed")
    ref["close"] = obj_in_palm()
    z_close = float(s.data.xpos[obj_body][2])
    p_up = p_grasp + np.array([0.0, 0.0, LIFT_M])
    move(p_grasp, p_up, 0.2, 1.0)
    phase("lifted")
    p_side = p_up + CARRY_M * np.asarray(case.carry_dir)
    move(p_up, p_side, CARRY_SPEED_M_S, 1.0)
    phase("carried")
    hold(p_side, HOLD_S, 1.0)
    phase("held")
    n_contacts = 0
    for i in range(s.data.ncon):
        c = s.data.contact[i]
        bodies = {int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])}
        if obj_body in bodies and bodies & hand_bodies:
            n_contacts += 1
    return GraspOutcome(
        lift_m=float(s.data.xpos[obj_body][2]) - z_close,
        slip_m=float(np.linalg.norm(obj_in_palm() - ref["close"])),
        slip_max_m=stats["slip_max"],
        penetration_m=stats["pen"],
        speed_max_m_s=stats["speed"],
        energy_max_j=stats["energy"],
        contacts_at_end=n_contacts,
        finite=finite and bool(np.all(np.isfinite(s.data.qpos))),
        obj_at_close_m=ref["close"],
        obj_at_end_m=obj_in_palm(),
    )


class _Rigs(dict[str, GraspRig]):
    """Rigs built on first use, once per module (the fast test needs only the Panda)."""

    def __missing__(self, name: str) -> GraspRig:
        r = load_robot(name)
        rig = self[name] = GraspRig(r, build_mjmodel(r))
        return rig


@pytest.fixture(scope="module")
def rigs() -> dict[str, GraspRig]:
    return _Rigs()


def _problems(o: GraspOutcome, mass_kg: float) -> list[str]:
    """The ways ``o`` falls short of a held grasp (empty if it held)."""
    out = []
    if not o.finite:
        out.append("non-finite state")
    if o.lift_m < LIFT_M - 2 * SLIP_MAX_M:
        out.append(f"lifted only {o.lift_m:.3f} m")
    if o.slip_m >= SLIP_MAX_M or not o.slip_max_m < 2 * SLIP_MAX_M:
        out.append(f"slip {o.slip_m * 1e3:.1f} mm (max {o.slip_max_m * 1e3:.1f} mm)")
    if o.penetration_m >= PENETRATION_MAX_M:
        out.append(f"penetration {o.penetration_m * 1e3:.2f} mm")
    if not o.speed_max_m_s < SPEED_MAX_M_S:
        out.append(f"object speed {o.speed_max_m_s:.2f} m/s")
    if not o.energy_max_j < 0.5 * mass_kg * SPEED_MAX_M_S**2:
        out.append(f"object kinetic energy {o.energy_max_j:.3f} J")
    if o.contacts_at_end == 0:
        out.append("no hand contact at the end")
    return out


def _check(rigs: dict[str, GraspRig], case: GraspCase) -> GraspOutcome:
    rig = rigs[case.robot]
    o = run_grasp(rig, case)
    mass = float(rig.model.body_mass[_body_id(rig.model, case.obj)])
    assert not _problems(o, mass), (case.id, _problems(o, mass), o)
    return o


FAST = CASES[3]  # panda can: the cheapest model


def test_panda_gripper_holds_the_can(rigs: dict[str, GraspRig]) -> None:
    assert FAST.robot == "panda" and FAST.obj == "can"
    _check(rigs, FAST)


@pytest.mark.slow
@pytest.mark.parametrize("case", [c for c in CASES if c is not FAST], ids=lambda c: c.id)
def test_grasp_holds(rigs: dict[str, GraspRig], case: GraspCase) -> None:
    _check(rigs, case)


def test_closing_on_air_is_caught(rigs: dict[str, GraspRig]) -> None:
    """The checks fail when the gripper closes 12 cm beside the can (so they can fail)."""
    beside = dataclasses.replace(FAST, obj_in_grasp_m=(0.0, 0.12, 0.025))
    rig = rigs["panda"]
    o = run_grasp(rig, beside)
    problems = _problems(o, 0.15)
    assert any(p.startswith("lifted only") for p in problems), problems
    assert any(p.startswith("no hand contact") for p in problems), problems
