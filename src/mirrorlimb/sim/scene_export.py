"""The simulated scene for the headset: its visual geometry once as glTF binary, its body poses
per tick.

:func:`export_scene` turns a MuJoCo model's visual geoms (geom groups 0-2, what MuJoCo's viewer
shows by default; fully transparent geoms are left out) into a GLB written by trimesh:

- one node per **moving** body (welded to a joint chain or a mocap body), named as the body,
  holding its geoms in the body's own frame; its streamed pose places it;
- ``world``: every other (static) geom, merged, in world coordinates; ``floor``: the static
  planes (a page in passthrough may hide them);
- under each of those a mesh node per distinct colour (``<body>.<k>``), one glTF material per
  geom ``rgba`` (a geom with a material and the default rgba takes the material's), alpha < 1
  blended;
- meshes are MuJoCo's compiled (already decimated) meshes, simplified further with
  fast-simplification when the scene would exceed ``max_triangles``; primitives (plane, box,
  sphere, ellipsoid, capsule, cylinder) are tessellated by trimesh.

Coordinates are the **robot frame** (metres, +X forward, +Z up; see docs/frames.md), not glTF's
+Y up: the page applies the one robot -> WebXR rotation. No normals are stored (the page shades
faces flat). The scene's ``extras.metadata.mirrorlimb`` lists the streamed bodies in stream
order and each arm's end-effector site.

:class:`BodyPoses` is the control thread's side of the pose stream: after each tick it copies
the moving bodies' world poses out of ``MjData`` into preallocated arrays (converting MuJoCo's
wxyz to xyzw) under a lock; the event loop copies the newest snapshot out with
:meth:`BodyPoses.read_into` and never touches MuJoCo itself.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64

#: Geom groups drawn (MuJoCo's viewer shows 0, 1 and 2 by default; 3+ hold collision geoms).
VISUAL_GROUPS: tuple[int, ...] = (0, 1, 2)
#: Triangle budget of a scene (the G1 scene's meshes alone have ~107k after load decimation).
DEFAULT_MAX_TRIANGLES = 100_000
#: Half extent of an infinite plane (MuJoCo plane size 0), m.
INFINITE_PLANE_HALF_M = 3.0
#: Smallest face count a simplified mesh is given.
MIN_MESH_FACES = 64
STATIC_NODE = "world"
FLOOR_NODE = "floor"
# MuJoCo's default geom rgba: a geom with a material and this rgba shows the material's colour.
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)
#: Bumped whenever the export's output changes, so cached files of older exports are not used.
EXPORT_VERSION = 2
_SPHERE_SUBDIVISIONS = 2
_ROUND_SECTIONS = 24


@dataclass(frozen=True)
class EndEffector:
    """An arm's end-effector site: the body carrying it and its pose in that body's frame."""

    body: str
    pos_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]


@dataclass(frozen=True)
class SceneExport:
    """The exported scene: the GLB, its content hash, the streamed bodies (in stream order)."""

    glb: bytes
    etag: str
    bodies: tuple[str, ...]
    body_ids: tuple[int, ...]
    triangles: int
    end_effectors: Mapping[str, EndEffector] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        """What the page needs besides the GLB (JSON-ready)."""
        return {
            "etag": self.etag,
            "bodies": list(self.bodies),
            "triangles": self.triangles,
            "glb_bytes": len(self.glb),
            "end_effectors": {
                arm: {"body": e.body, "position": list(e.pos_m), "orientation": list(e.quat_xyzw)}
                for arm, e in self.end_effectors.items()
            },
        }


def _name(m: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(m, obj, i) or f"{obj.name.lower().removeprefix('mjobj_')}_{i}"


def moving_bodies(m: mujoco.MjModel) -> list[int]:
    """Ids of the bodies that can move: not welded to the world, or mocap bodies."""
    return [b for b in range(1, m.nbody) if m.body_weldid[b] != 0 or m.body_mocapid[b] >= 0]


def _visual_geoms(m: mujoco.MjModel, groups: tuple[int, ...]) -> list[int]:
    return [g for g in range(m.ngeom) if int(m.geom_group[g]) in groups and _rgba(m, g)[3] > 0.0]


def _rgba(m: mujoco.MjModel, g: int) -> tuple[float, float, float, float]:
    rgba = tuple(float(v) for v in m.geom_rgba[g])
    mat = int(m.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
        rgba = tuple(float(v) for v in m.mat_rgba[mat])
    r, gr, b, a = (round(v, 4) for v in rgba)
    return (r, gr, b, a)


def _mesh_arrays(m: mujoco.MjModel, mesh_id: int) -> tuple[F64, NDArray[np.int64]]:
    """A mesh's vertices (welded: MuJoCo may keep copies of a vertex, which would stop the
    simplifier at seams) and faces, degenerate faces dropped."""
    v0, nv = int(m.mesh_vertadr[mesh_id]), int(m.mesh_vertnum[mesh_id])
    f0, nf = int(m.mesh_faceadr[mesh_id]), int(m.mesh_facenum[mesh_id])
    raw = np.asarray(m.mesh_vert[v0 : v0 + nv], dtype=np.float64)
    verts, inverse = np.unique(raw, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[np.asarray(m.mesh_face[f0 : f0 + nf], dtype=np.int64)]
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    return verts, faces[(a != b) & (b != c) & (a != c)]


def _primitive(m: mujoco.MjModel, g: int) -> Any:
    """A trimesh of primitive geom ``g`` in the geom's frame (None for unsupported types)."""
    import trimesh

    t = int(m.geom_type[g])
    size = m.geom_size[g]
    G = mujoco.mjtGeom
    if t == G.mjGEOM_PLANE:
        hx = float(size[0]) or INFINITE_PLANE_HALF_M
        hy = float(size[1]) or INFINITE_PLANE_HALF_M
        verts = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
        return trimesh.Trimesh(verts, np.array([[0, 1, 2], [0, 2, 3]]), process=False)
    if t == G.mjGEOM_BOX:
        return trimesh.creation.box(extents=2.0 * np.asarray(size, dtype=np.float64))
    if t == G.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=float(size[0]))
    if t == G.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=1.0)
        mesh.apply_scale(np.asarray(size, dtype=np.float64))
        return mesh
    if t == G.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(
            height=2.0 * float(size[1]), radius=float(size[0]), count=[_ROUND_SECTIONS, 8]
        )
    if t == G.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(
            radius=float(size[0]), height=2.0 * float(size[1]), sections=_ROUND_SECTIONS
        )
    return None


def _pose_matrix(pos: NDArray[np.floating], quat_wxyz: NDArray[np.floating]) -> F64:
    T = np.eye(4)
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, dtype=np.float64))
    T[:3, :3] = mat.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _simplify(
    verts: F64, faces: NDArray[np.int64], target_faces: int
) -> tuple[F64, NDArray[np.int64]]:
    import fast_simplification

    points, tris = fast_simplification.simplify(
        verts.astype(np.float32), faces.astype(np.int32), target_count=target_faces
    )[:2]
    return np.asarray(points, dtype=np.float64), np.asarray(tris, dtype=np.int64)


def _simplified_meshes(
    m: mujoco.MjModel, geoms: list[int], max_triangles: int
) -> dict[int, tuple[F64, NDArray[np.int64]]]:
    """Vertices and faces of every mesh the visual geoms use, simplified where the whole
    scene (meshes as often as geoms use them, plus tessellated primitives) would exceed
    ``max_triangles``. fast-simplification lands near, not at, its target: a result above
    the budget is simplified again from the source with a proportionally smaller target."""
    uses: dict[int, int] = {}
    for g in geoms:
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            uses[int(m.geom_dataid[g])] = uses.get(int(m.geom_dataid[g]), 0) + 1
    source = {i: _mesh_arrays(m, i) for i in sorted(uses)}
    prim = sum(len(p.faces) for g in geoms if (p := _primitive(m, g)) is not None)
    room = max_triangles - prim
    if room < MIN_MESH_FACES * len(source):
        raise RobotError(
            f"scene triangle budget {max_triangles} is too small: its primitives take {prim} "
            f"and {len(source)} meshes need {MIN_MESH_FACES} each"
        )

    def count(meshes: Mapping[int, tuple[F64, NDArray[np.int64]]]) -> int:
        return sum(len(f) * uses[i] for i, (_, f) in meshes.items())

    got = count(source)
    if got <= room:
        return source
    ratio = 1.0
    for _ in range(8):
        ratio *= 0.98 * room / got
        out = {}
        for i, (verts, faces) in source.items():
            target = max(MIN_MESH_FACES, math.floor(len(faces) * ratio))
            out[i] = _simplify(verts, faces, target) if len(faces) > target else (verts, faces)
        got = count(out)
        if got <= room:
            return out
    raise RobotError(f"cannot simplify the scene to {max_triangles} triangles (got {got + prim})")


def export_scene(
    m: mujoco.MjModel,
    *,
    max_triangles: int = DEFAULT_MAX_TRIANGLES,
    groups: tuple[int, ...] = VISUAL_GROUPS,
    ee_sites: Mapping[str, str] | None = None,
) -> SceneExport:
    """The visual scene of ``m`` as GLB (see the module docstring); ``ee_sites`` maps arm name
    to its end-effector site (its body is streamed even if it draws nothing).

    Reads only the model (and its own ``MjData`` for the static geoms' world poses), so it may
    run in a worker thread while the control thread steps another ``MjData`` of this model.
    """
    import trimesh

    if max_triangles < 1:
        raise ValueError(f"max_triangles = {max_triangles}: must be >= 1")
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    geoms = _visual_geoms(m, groups)
    simplified = _simplified_meshes(m, geoms, max_triangles)

    moving = set(moving_bodies(m))
    ee: dict[str, EndEffector] = {}
    ee_bodies: set[int] = set()
    for arm, site in (ee_sites or {}).items():
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
        if sid < 0:
            raise RobotError(f"arm {arm}: no site {site!r} in the model")
        bid = int(m.site_bodyid[sid])
        q = m.site_quat[sid]
        ee[arm] = EndEffector(
            _name(m, mujoco.mjtObj.mjOBJ_BODY, bid),
            (float(m.site_pos[sid][0]), float(m.site_pos[sid][1]), float(m.site_pos[sid][2])),
            (float(q[1]), float(q[2]), float(q[3]), float(q[0])),
        )
        ee_bodies.add(bid)

    # node name -> rgba -> list of trimesh parts (in the node's frame)
    parts: dict[str, dict[tuple[float, float, float, float], list[Any]]] = {}
    for g in geoms:
        b = int(m.geom_bodyid[g])
        if int(m.geom_type[g]) == mujoco.mjtGeom.mjGEOM_MESH:
            verts, faces = simplified[int(m.geom_dataid[g])]
            mesh = trimesh.Trimesh(verts.copy(), faces.copy(), process=False)
        else:
            mesh = _primitive(m, g)
            if mesh is None:
                continue
        if b in moving:
            node = _name(m, mujoco.mjtObj.mjOBJ_BODY, b)
            T = _pose_matrix(m.geom_pos[g], m.geom_quat[g])
        else:
            is_plane = int(m.geom_type[g]) == mujoco.mjtGeom.mjGEOM_PLANE
            node = FLOOR_NODE if is_plane else STATIC_NODE
            xmat = data.geom_xmat[g].reshape(3, 3)
            T = np.eye(4)
            T[:3, :3] = xmat
            T[:3, 3] = data.geom_xpos[g]
        mesh.apply_transform(T)
        parts.setdefault(node, {}).setdefault(_rgba(m, g), []).append(mesh)

    streamed = [b for b in sorted(moving) if b in ee_bodies or _name_in(m, b, parts)]
    names = tuple(_name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in streamed)

    scene = trimesh.Scene(base_frame="scene")
    materials: dict[tuple[float, float, float, float], Any] = {}
    triangles = 0

    def add_node(node: str, T: F64) -> None:
        nonlocal triangles
        scene.graph.update(frame_from="scene", frame_to=node, matrix=T)
        for k, (rgba, meshes) in enumerate(sorted(parts.get(node, {}).items())):
            mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
            mat = materials.get(rgba)
            if mat is None:
                mat = materials[rgba] = trimesh.visual.material.PBRMaterial(
                    name=f"rgba_{len(materials)}",
                    baseColorFactor=[round(c * 255) for c in rgba],
                    metallicFactor=0.0,
                    roughnessFactor=0.8,
                    alphaMode="BLEND" if rgba[3] < 1.0 else "OPAQUE",
                    doubleSided=node == FLOOR_NODE,
                )
            mesh.visual = trimesh.visual.TextureVisuals(material=mat)
            triangles += len(mesh.faces)
            scene.add_geometry(
                mesh, node_name=f"{node}.{k}", geom_name=f"{node}.{k}", parent_node_name=node
            )

    for node in (STATIC_NODE, FLOOR_NODE):
        if node in parts:
            add_node(node, np.eye(4))
    for b, name in zip(streamed, names, strict=True):
        add_node(name, _pose_matrix(data.xpos[b], data.xquat[b]))
    scene.metadata["mirrorlimb"] = {
        "version": 1,
        "frame": "robot (+X forward, +Y left, +Z up, metres)",
        "bodies": list(names),
        "end_effectors": {
            arm: {"body": e.body, "position": list(e.pos_m), "orientation": list(e.quat_xyzw)}
            for arm, e in ee.items()
        },
    }
    glb = trimesh.exchange.gltf.export_glb(scene, include_normals=False)
    return SceneExport(glb, _etag(glb), names, tuple(streamed), triangles, ee)


def _name_in(m: mujoco.MjModel, b: int, parts: Mapping[str, object]) -> bool:
    return _name(m, mujoco.mjtObj.mjOBJ_BODY, b) in parts


def default_cache_dir() -> Path:
    """Per-user cache directory for exported scenes."""
    import platformdirs

    return Path(platformdirs.user_cache_dir("mirrorlimb")) / "scenes"


def _model_key(m: mujoco.MjModel, params: Mapping[str, Any]) -> str:
    buf = np.empty(mujoco.mj_sizeModel(m), dtype=np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    h = hashlib.sha256(buf.tobytes())
    h.update(json.dumps({"v": EXPORT_VERSION, **params}, sort_keys=True).encode())
    return h.hexdigest()[:32]


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_or_export_scene(
    m: mujoco.MjModel,
    *,
    cache_dir: Path | None = None,
    max_triangles: int = DEFAULT_MAX_TRIANGLES,
    groups: tuple[int, ...] = VISUAL_GROUPS,
    ee_sites: Mapping[str, str] | None = None,
) -> SceneExport:
    """:func:`export_scene`, cached under ``cache_dir`` (default: the per-user cache) by the
    SHA-256 of the compiled model and the parameters: the export simplifies meshes (seconds for
    the G1 scene), a cache hit takes ~0.1 s. An unreadable or unwritable cache only costs the
    export."""
    params = {"max_triangles": max_triangles, "groups": list(groups), "ee": dict(ee_sites or {})}
    base = (cache_dir if cache_dir is not None else default_cache_dir()) / _model_key(m, params)
    glb_path, meta_path = base.with_suffix(".glb"), base.with_suffix(".json")
    try:
        meta = json.loads(meta_path.read_text())
        glb = glb_path.read_bytes()
        if meta.get("etag") == _etag(glb):
            ee = {
                arm: EndEffector(e["body"], tuple(e["position"]), tuple(e["orientation"]))
                for arm, e in meta["end_effectors"].items()
            }
            return SceneExport(
                glb, meta["etag"], tuple(meta["bodies"]), tuple(meta["body_ids"]),
                int(meta["triangles"]), ee,
            )  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError):
        pass
    ex = export_scene(m, max_triangles=max_triangles, groups=groups, ee_sites=ee_sites)
    try:
        _write_atomic(glb_path, ex.glb)
        meta = {**ex.info(), "body_ids": list(ex.body_ids)}
        _write_atomic(meta_path, json.dumps(meta).encode())
    except OSError:
        pass
    return ex


def _etag(glb: bytes) -> str:
    return '"sha256-' + hashlib.sha256(glb).hexdigest()[:32] + '"'


class BodyPoses:
    """The newest world poses of the streamed bodies, published by the control thread.

    :meth:`publish` (control thread, after a tick) copies ``xpos`` / ``xquat`` rows of
    ``body_ids`` into preallocated arrays, reordering MuJoCo's wxyz to xyzw, under a lock;
    it allocates nothing. :meth:`read_into` (event loop) copies the newest snapshot out.
    ``xpos`` (nbody, 3) and ``xquat`` (nbody, 4) are ``MjData.xpos`` / ``MjData.xquat`` (views
    into MuJoCo's memory, kept for the life of the data).
    """

    def __init__(self, xpos: F64, xquat_wxyz: F64, body_ids: tuple[int, ...]) -> None:
        ids = np.asarray(body_ids, dtype=np.intp)
        nbody = xpos.shape[0]
        if xpos.shape != (nbody, 3) or xquat_wxyz.shape != (nbody, 4):
            raise ValueError(f"xpos {xpos.shape} / xquat {xquat_wxyz.shape}: need (n,3) / (n,4)")
        if ids.size and (ids.min() < 0 or ids.max() >= nbody):
            raise ValueError(f"body ids {body_ids} outside 0..{nbody - 1}")
        self.n = int(ids.size)
        self._xpos_flat = xpos.reshape(-1)
        self._xquat_flat = xquat_wxyz.reshape(-1)
        views = np.shares_memory(self._xpos_flat, xpos)
        if not (views and np.shares_memory(self._xquat_flat, xquat_wxyz)):
            raise ValueError("xpos / xquat must be contiguous (MjData's arrays are)")
        self._pos_idx = (ids[:, None] * 3 + np.arange(3)).reshape(-1)
        # xyzw <- wxyz: take w last
        self._quat_idx = (ids[:, None] * 4 + np.array([1, 2, 3, 0])).reshape(-1)
        self._pos = np.zeros(3 * self.n)
        self._quat = np.zeros(4 * self.n)
        self._quat[3::4] = 1.0
        self._lock = threading.Lock()
        self.seq = 0
        self.t_ns = 0
        self.sim_time_s = 0.0
        self.flags = 0

    def publish(self, t_ns: int, sim_time_s: float, flags: int = 0) -> None:
        """Copy the current poses (call between physics steps, on the stepping thread)."""
        with self._lock:
            np.take(self._xpos_flat, self._pos_idx, out=self._pos)
            np.take(self._xquat_flat, self._quat_idx, out=self._quat)
            self.seq += 1
            self.t_ns = t_ns
            self.sim_time_s = sim_time_s
            self.flags = flags

    def read_into(self, pos_out: F64, quat_out: F64) -> tuple[int, int, float, int]:
        """Copy the newest snapshot into ``pos_out`` (n, 3) m and ``quat_out`` (n, 4) xyzw;
        returns ``(seq, t_ns, sim_time_s, flags)``; seq 0 = nothing published yet."""
        if pos_out.shape != (self.n, 3) or quat_out.shape != (self.n, 4):
            raise ValueError(f"need ({self.n}, 3) and ({self.n}, 4) outputs")
        with self._lock:
            pos_out.reshape(-1)[:] = self._pos
            quat_out.reshape(-1)[:] = self._quat
            return self.seq, self.t_ns, self.sim_time_s, self.flags
