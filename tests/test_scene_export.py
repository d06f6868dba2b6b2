"""scene_export: the GLB read back with trimesh, the triangle budget, the cache, BodyPoses."""

from __future__ import annotations

import io
import json
import struct
import tracemalloc
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import trimesh

from mirrorlimb.robots import Robot
from mirrorlimb.sim import scene_export as se
from mirrorlimb.sim.mjcf import build_mjmodel

SCENE_XML = """
<mujoco>
  <asset><material name="wood" rgba="0.6 0.4 0.2 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="table" type="box" pos="0.5 0 0.4" size="0.3 0.4 0.02" material="wood"/>
    <geom name="hidden" type="box" pos="0 0 1" size="0.1 0.1 0.1" rgba="1 0 0 0"/>
    <geom name="collision_only" type="sphere" pos="0 0 2" size="0.1" group="3"/>
    <body name="arm" pos="0 0 1">
      <joint type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" rgba="0.9 0.9 0.9 1"/>
      <geom type="cylinder" pos="0.3 0 0" size="0.04 0.02" rgba="0.2 0.2 0.8 1"/>
      <body name="hand" pos="0.3 0 0">
        <joint type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
        <site name="ee" pos="0.05 0 0" quat="0.7071068 0 0.7071068 0"/>
      </body>
    </body>
    <body name="cube" pos="0.5 0.1 0.5">
      <freejoint/>
      <geom type="box" pos="0.01 0 0" size="0.02 0.03 0.04" rgba="0.8 0.1 0.1 1"/>
      <geom type="ellipsoid" pos="0 0 0.1" size="0.02 0.03 0.01" rgba="0.8 0.1 0.1 0.5"/>
    </body>
    <body name="target" mocap="true" pos="0 1 1">
      <geom type="sphere" size="0.02" rgba="0 1 0 1"/>
    </body>
    <body name="empty_mover" pos="0 0 0.5">
      <joint type="slide"/><inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(SCENE_XML)


def _load(glb: bytes) -> Any:
    return trimesh.load(io.BytesIO(glb), file_type="glb")


def _gltf(glb: bytes) -> dict[str, Any]:
    """The glTF JSON chunk of a GLB (12-byte header, then chunk length, type, JSON)."""
    magic, version, _ = struct.unpack_from("<4sII", glb, 0)
    assert magic == b"glTF" and version == 2
    n, kind = struct.unpack_from("<I4s", glb, 12)
    assert kind == b"JSON"
    doc: dict[str, Any] = json.loads(glb[20 : 20 + n])
    return doc


def _children(doc: dict[str, Any]) -> dict[str, list[str]]:
    """Node name -> names of its child nodes; "" -> the scene's root nodes."""
    nodes = doc["nodes"]
    out = {"": [nodes[i]["name"] for i in doc["scenes"][0]["nodes"]]}
    for n in nodes:
        out[n["name"]] = [nodes[i]["name"] for i in n.get("children", [])]
    return out


def _node_triangles(glb: bytes, node: str) -> int:
    """Triangles of the mesh nodes directly under ``node`` (loaded with trimesh)."""
    scene = _load(glb)
    return sum(len(scene.geometry[c].faces) for c in _children(_gltf(glb))[node])


def test_nodes_are_the_moving_bodies_plus_the_merged_static_geometry(
    model: mujoco.MjModel,
) -> None:
    ex = se.export_scene(model, ee_sites={"right": "ee"})
    # "hand" draws nothing but carries the end-effector site; "empty_mover" neither: left out
    assert ex.bodies == ("arm", "hand", "cube", "target")
    assert ex.end_effectors["right"].body == "hand"
    np.testing.assert_allclose(ex.end_effectors["right"].pos_m, [0.05, 0, 0])
    np.testing.assert_allclose(ex.end_effectors["right"].quat_xyzw, [0, 0.7071068, 0, 0.7071068])
    doc = _gltf(ex.glb)
    tree = _children(doc)
    assert set(tree[""]) == {"world", "floor", "arm", "hand", "cube", "target"}
    assert doc["scenes"][0]["extras"]["mirrorlimb"]["bodies"] == list(ex.bodies)
    # table (12) in "world"; the transparent and collision-only geoms are not drawn
    assert _node_triangles(ex.glb, "world") == 12
    assert _node_triangles(ex.glb, "floor") == 2
    assert tree["hand"] == []
    # two colours on the cube: a mesh node (and material) each, the half-transparent blended
    assert len(tree["cube"]) == 2
    assert {m["alphaMode"] for m in doc["materials"]} == {"OPAQUE", "BLEND"}
    scene = _load(ex.glb)
    assert sum(len(g.faces) for g in scene.geometry.values()) == ex.triangles


def test_geometry_is_in_the_body_frame_and_colours_come_from_rgba(
    model: mujoco.MjModel,
) -> None:
    glb = se.export_scene(model).glb
    scene = _load(glb)
    tree = _children(_gltf(glb))
    cube_box = next(
        scene.geometry[c]
        for c in tree["cube"]
        if scene.geometry[c].visual.material.alphaMode == "OPAQUE"
    )
    # the box geom sits 1 cm along the body's x: bounds in the body frame, not the world
    expected = [[-0.01, -0.03, -0.04], [0.03, 0.03, 0.04]]
    np.testing.assert_allclose(cube_box.bounds, expected, atol=1e-6)
    np.testing.assert_allclose(cube_box.visual.material.baseColorFactor, [204, 26, 26, 255], atol=1)
    table = scene.geometry[tree["world"][0]]
    # static geometry in world coordinates, with the material's colour (default geom rgba)
    np.testing.assert_allclose(table.bounds, [[0.2, -0.4, 0.38], [0.8, 0.4, 0.42]], atol=1e-6)
    np.testing.assert_allclose(table.visual.material.baseColorFactor, [153, 102, 51, 255], atol=1)
    # a body node's own transform is its initial world pose (column-major 4x4)
    cube = next(n for n in _gltf(glb)["nodes"] if n["name"] == "cube")
    np.testing.assert_allclose(cube["matrix"][12:15], [0.5, 0.1, 0.5], atol=1e-9)


def test_g1_scene_within_its_triangle_budget(g1: Robot, tmp_path: Path) -> None:
    m = build_mjmodel(g1)
    ee = {arm.name: arm.ee_frame for arm in g1.arms}
    ex = se.load_or_export_scene(m, cache_dir=tmp_path, ee_sites=ee)
    assert 50_000 < ex.triangles <= se.DEFAULT_MAX_TRIANGLES
    scene = _load(ex.glb)
    assert sum(len(g.faces) for g in scene.geometry.values()) == ex.triangles
    moving = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in se.moving_bodies(m)}
    assert set(ex.bodies) <= moving
    assert {"left_hand_palm_link", "right_hand_palm_link"} <= set(ex.bodies)
    roots = set(_children(_gltf(ex.glb))[""])
    assert roots == {*ex.bodies, "world", "floor"}
    # a smaller budget is met too (meshes simplified further)
    small = se.export_scene(m, max_triangles=60_000, ee_sites=ee)
    assert small.triangles <= 60_000
    with pytest.raises(se.RobotError, match="too small"):
        se.export_scene(m, max_triangles=1000)


def test_cache_returns_the_same_export_without_exporting_again(
    model: mujoco.MjModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = se.load_or_export_scene(model, cache_dir=tmp_path, ee_sites={"right": "ee"})
    assert len(list(tmp_path.glob("*.glb"))) == 1

    def no_export(*args: Any, **kwargs: Any) -> se.SceneExport:
        raise AssertionError("exported although cached")

    monkeypatch.setattr(se, "export_scene", no_export)
    again = se.load_or_export_scene(model, cache_dir=tmp_path, ee_sites={"right": "ee"})
    assert again == first
    # other parameters are another cache entry; a damaged file is exported anew
    monkeypatch.undo()
    se.load_or_export_scene(model, cache_dir=tmp_path, max_triangles=5000)
    assert len(list(tmp_path.glob("*.glb"))) == 2
    next(tmp_path.glob("*.glb")).write_bytes(b"garbage")
    assert se.load_or_export_scene(model, cache_dir=tmp_path).etag.startswith('"sha256-')


def test_body_poses_publish_copies_xyzw_without_allocating(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    data.qpos[:] = np.random.default_rng(1).normal(size=model.nq)
    mujoco.mj_forward(model, data)
    ids = (1, 3, 4)
    poses = se.BodyPoses(data.xpos, data.xquat, ids)
    pos, quat = np.zeros((3, 3)), np.zeros((3, 4))
    assert poses.read_into(pos, quat)[0] == 0
    poses.publish(5, 1.25, flags=2)
    seq, t_ns, sim_t, flags = poses.read_into(pos, quat)
    assert (seq, t_ns, sim_t, flags) == (1, 5, 1.25, 2)
    np.testing.assert_array_equal(pos, data.xpos[list(ids)])
    np.testing.assert_array_equal(quat, data.xquat[list(ids)][:, [1, 2, 3, 0]])
    for _ in range(100):
        poses.publish(6, 1.5)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(1000):
        poses.publish(6, 1.5)
    growth = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(before, "filename"))
    tracemalloc.stop()
    assert growth < 4096
    with pytest.raises(ValueError, match="outside"):
        se.BodyPoses(data.xpos, data.xquat, (99,))
    with pytest.raises(ValueError, match="need"):
        poses.read_into(np.zeros((2, 3)), quat)
