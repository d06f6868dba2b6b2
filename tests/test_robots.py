"""Robot definitions: loading, joint order, Pinocchio vs MuJoCo kinematics, mesh cache, CLI."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from mirrorlimb.cli import main
from mirrorlimb.config import SimConfig
from mirrorlimb.errors import RobotError
from mirrorlimb.robots import Robot, load_robot, load_robot_dir, robot_names
from mirrorlimb.robots import definition as robots
from mirrorlimb.sim.mjcf import build_mjmodel, build_mjspec

ROBOTS = ("g1_dex", "panda")


@pytest.fixture(scope="module")
def loaded() -> dict[str, tuple[Robot, mujoco.MjModel]]:
    out = {}
    for name in ROBOTS:
        r = load_robot(name)
        out[name] = (r, build_mjmodel(r))
    return out


def test_robot_names_lists_both() -> None:
    names = robot_names()
    assert set(ROBOTS) <= set(names)
    assert names == sorted(names)


@pytest.mark.parametrize("bad", ["nope", "", "../g1_dex", "g1_dex/..", "G1_DEX "])
def test_unknown_robot_lists_valid_names(bad: str) -> None:
    with pytest.raises(RobotError) as exc:
        load_robot(bad)
    assert "g1_dex" in str(exc.value) and "panda" in str(exc.value)


def test_cli_robots_lists_both(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "g1_dex:" in out and "panda:" in out
    assert "left fingertips (7 DoF)" in out and "right gripper (2 DoF)" in out


def test_g1_joint_order_is_the_reduced_pinocchio_order(
    loaded: dict[str, tuple[Robot, mujoco.MjModel]],
) -> None:
    r, _ = loaded["g1_dex"]
    model = r.pin_model
    assert r.joint_names == tuple(model.names[1:])
    assert len(r.joint_names) == 28 == model.nq == model.nv
    assert not any("hip" in n or "knee" in n or "waist" in n for n in r.joint_names)
    for side in ("left", "right"):
        arm, hand = r.arm(side), r.hand(side)
        assert hand is not None and hand.kind == "fingertips"
        assert len(arm.joint_names) == 7 and len(hand.joint_names) == 7
        assert [r.joint_names[i] for i in r.indices(arm.joint_names)] == list(arm.joint_names)
    assert np.all(r.q_lower_rad <= r.q_home_rad) and np.all(r.q_home_rad <= r.q_upper_rad)
    assert np.all(r.v_max_rad_s > 0)
    assert r.physics_dt_s == pytest.approx(0.002)


def test_panda_specs(loaded: dict[str, tuple[Robot, mujoco.MjModel]]) -> None:
    r, _ = loaded["panda"]
    assert [a.name for a in r.arms] == ["right"]
    hand = r.hand("right")
    assert hand is not None and hand.kind == "gripper" and len(hand.joint_names) == 2
    assert r.hand("left") is None
    with pytest.raises(RobotError, match="no 'left' arm"):
        r.arm("left")
    with pytest.raises(RobotError, match="not controlled joints"):
        r.indices(["panda_joint1", "nope"])


def _fk_errors(r: Robot, m: mujoco.MjModel, n: int, seed: int) -> tuple[float, float]:
    """Largest position (m) and rotation (rad) gap between Pinocchio frames and MuJoCo sites."""
    d = mujoco.MjData(m)
    pd = r.pin_model.createData()
    qadr = [
        m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in r.joint_names
    ]
    rng = np.random.default_rng(seed)
    worst_pos = worst_rot = 0.0
    for _ in range(n):
        q = rng.uniform(r.q_lower_rad, r.q_upper_rad)
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        pin.framesForwardKinematics(r.pin_model, pd, q)
        for name in r.frame_names:
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
            assert sid >= 0, name
            oMf = pd.oMf[r.pin_model.getFrameId(name)]
            worst_pos = max(worst_pos, float(np.linalg.norm(oMf.translation - d.site_xpos[sid])))
            R_gap = oMf.rotation.T @ d.site_xmat[sid].reshape(3, 3)
            worst_rot = max(worst_rot, float(np.linalg.norm(pin.log3(R_gap))))
    return worst_pos, worst_rot


@pytest.mark.parametrize("name", ROBOTS)
def test_fk_agrees_between_pinocchio_and_mujoco(
    loaded: dict[str, tuple[Robot, mujoco.MjModel]], name: str
) -> None:
    r, m = loaded[name]
    names = set(r.frame_names)
    for arm in r.arms:
        assert arm.ee_frame in names
    for hand in r.hands:
        assert set(hand.tip_frames.values()) <= names
    pos_err, rot_err = _fk_errors(r, m, 100, seed=1)
    assert pos_err < 1e-6
    assert rot_err < 1e-6


def test_locking_a_joint_at_a_nonzero_angle_keeps_fk_consistent(tmp_path: Path) -> None:
    folder = tmp_path / "panda_locked"
    shutil.copytree(robots.robot_defs_dir() / "panda", folder)
    text = (folder / "robot.toml").read_text()
    text = text.replace('"panda_joint6", "panda_joint7"]', '"panda_joint6"]', 1)
    # drop joint 7's rest value, whatever the home is
    text, n_rest = re.subn(r"(rest_q_rad = \[[^\]]*), [^,\]]+\]", r"\1]", text, count=1)
    assert n_rest == 1
    text = text.replace(
        'joints = ["panda_joint5", "panda_joint6", "panda_joint7"]',
        'joints = ["panda_joint5", "panda_joint6"]',
    )
    text = text.replace(
        "[[frames]]",
        '[lock]\njoints = ["panda_joint7"]\nq_rad = { panda_joint7 = 0.7 }\n\n[[frames]]',
        1,
    )
    (folder / "robot.toml").write_text(text)
    r = load_robot_dir(folder, SimConfig(decimate_meshes=False))
    assert "panda_joint7" not in r.joint_names and len(r.joint_names) == 8
    pos_err, rot_err = _fk_errors(r, build_mjmodel(r), 20, seed=2)
    assert pos_err < 1e-6 and rot_err < 1e-6
    # The locked angle matters: the hand is turned by 0.7 rad about joint 7's axis.
    pd = r.pin_model.createData()
    pin.framesForwardKinematics(r.pin_model, pd, r.q_home_rad)
    ref = load_robot("panda")
    pref = ref.pin_model.createData()
    q_ref = ref.q_home_rad.copy()
    q_ref[ref.indices(["panda_joint7"])] = 0.7
    pin.framesForwardKinematics(ref.pin_model, pref, q_ref)
    fid, fref = (
        r.pin_model.getFrameId("right_finger1_tip"),
        ref.pin_model.getFrameId("right_finger1_tip"),
    )
    assert np.allclose(pd.oMf[fid].translation, pref.oMf[fref].translation, atol=1e-9)


def test_bad_robot_toml_is_a_robot_error(tmp_path: Path) -> None:
    folder = tmp_path / "broken"
    shutil.copytree(robots.robot_defs_dir() / "panda", folder)
    toml = folder / "robot.toml"
    good = toml.read_text()
    toml.write_text("mystery = 1\n" + good)
    with pytest.raises(RobotError, match="unknown keys"):
        load_robot_dir(folder)
    toml.write_text(good.replace('ee_frame = "right_ee"', 'ee_frame = "nowhere"'))
    with pytest.raises(RobotError, match="nowhere"):
        load_robot_dir(folder)
    toml.write_text(
        good.replace(
            'joints = ["panda_finger_joint1", "panda_finger_joint2"]\nkp',
            'joints = ["panda_finger_joint1"]\nkp',
        )
    )
    with pytest.raises(RobotError, match="panda_finger_joint2"):
        load_robot_dir(folder)


def test_collision_classes(loaded: dict[str, tuple[Robot, mujoco.MjModel]]) -> None:
    _, m = loaded["g1_dex"]

    def bits(body: str) -> set[tuple[int, int]]:
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
        return {
            (int(m.geom_contype[g]), int(m.geom_conaffinity[g]))
            for g in range(m.ngeom)
            if m.geom_bodyid[g] == bid and (m.geom_contype[g] or m.geom_conaffinity[g])
        }

    ((hand_ct, hand_ca),) = bits("left_hand_index_1_link")
    ((box_ct, box_ca),) = bits("box")
    ((torso_ct, torso_ca),) = bits("torso_link")
    assert hand_ct & box_ca and box_ct & hand_ca  # hands touch objects
    assert not (hand_ct & torso_ca) and not (torso_ct & hand_ca)  # default: no arm/torso contact
    r2 = load_robot("g1_dex", SimConfig(arm_self_collision=True))
    spec = build_mjspec(r2)
    ca = {g.parent.name: (g.contype, g.conaffinity) for g in spec.geoms if g.contype}
    assert ca["left_elbow_link"][0] & ca["torso_link"][1]


def test_mesh_cache_second_load_hits(tmp_path: Path) -> None:
    cfg = SimConfig(decimate_meshes=True, decimate_faces=100, mesh_cache_dir=str(tmp_path))
    r1 = load_robot("panda", cfg)
    m1 = build_mjmodel(r1)
    assert r1.mesh_stats["misses"] > 0 and r1.mesh_stats["hits"] == 0
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files and all(p.endswith("_f100.stl") for p in files)
    r2 = load_robot("panda", cfg)
    m2 = build_mjmodel(r2)
    assert r2.mesh_stats["misses"] == 0 and r2.mesh_stats["hits"] == r1.mesh_stats["misses"]
    assert sorted(p.name for p in tmp_path.iterdir()) == files
    assert m1.nmesh == m2.nmesh and m1.nmeshface == m2.nmeshface
    full = build_mjmodel(load_robot("panda", SimConfig(decimate_meshes=False)))
    assert m1.nmeshface < full.nmeshface
    # Another face target is another key: simplified again.
    r3 = load_robot("panda", SimConfig(decimate_faces=150, mesh_cache_dir=str(tmp_path)))
    build_mjmodel(r3)
    assert r3.mesh_stats["misses"] > 0


def test_decimated_mesh_has_fewer_faces(tmp_path: Path) -> None:
    from mirrorlimb.robots.meshes import MeshCache, read_stl

    src = (
        robots.share_dir()
        / "example-robot-data/robots/g1_description/meshes/left_hand_index_1_link.STL"
    )
    cache = MeshCache(tmp_path)
    out = cache.decimated(src, 2000)
    tri_src, tri_out = read_stl(src), read_stl(out)
    assert len(tri_out) <= 1.1 * 2000 < len(tri_src)  # the simplifier lands near its target
    # The simplified mesh keeps the finger's size (bounding boxes within 3 mm).
    lo_s, hi_s = tri_src.reshape(-1, 3).min(0), tri_src.reshape(-1, 3).max(0)
    lo_o, hi_o = tri_out.reshape(-1, 3).min(0), tri_out.reshape(-1, 3).max(0)
    assert np.allclose(lo_s, lo_o, atol=3e-3) and np.allclose(hi_s, hi_o, atol=3e-3)
    assert cache.misses == 1 and cache.hits == 0
    again = MeshCache(tmp_path)
    assert again.decimated(src, 2000) == out and again.hits == 1 and again.misses == 0


def test_a_robot_is_just_a_folder_on_the_search_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "my_panda"
    shutil.copytree(robots.robot_defs_dir() / "panda", folder)
    toml = folder / "robot.toml"
    toml.write_text(
        toml.read_text().replace("pos_m = [0.0, 0.0, 0.7]", "pos_m = [0.0, 0.5, 0.7]", 1)
    )
    monkeypatch.setenv(robots.ROBOT_PATH_ENV, str(tmp_path))
    assert "my_panda" in robot_names() and "g1_dex" in robot_names()
    assert main(["robots"]) == 0
    assert "my_panda:" in capsys.readouterr().out
    r = load_robot("my_panda")
    pos_err, _ = _fk_errors(r, build_mjmodel(r), 5, seed=3)
    assert pos_err < 1e-6
    pd = r.pin_model.createData()
    pin.framesForwardKinematics(r.pin_model, pd, r.q_home_rad)
    assert pd.oMf[r.pin_model.getFrameId("right_ee")].translation[1] == pytest.approx(0.5, abs=1e-6)


def test_scene_fragment_names_are_kept_and_checked(
    loaded: dict[str, tuple[Robot, mujoco.MjModel]], tmp_path: Path
) -> None:
    _, m = loaded["panda"]
    for obj, name in (
        (mujoco.mjtObj.mjOBJ_BODY, "box"),
        (mujoco.mjtObj.mjOBJ_GEOM, "table_top"),
        (mujoco.mjtObj.mjOBJ_MATERIAL, "table_wood"),
        (mujoco.mjtObj.mjOBJ_JOINT, "can"),
    ):
        assert mujoco.mj_name2id(m, obj, name) >= 0, name
    folder = tmp_path / "panda_bad_scene"
    shutil.copytree(robots.robot_defs_dir() / "panda", folder)
    scene = folder / "scene.xml"
    scene.write_text(
        scene.read_text().replace(
            "</worldbody>", '</worldbody><actuator><motor joint="can"/></actuator>'
        )
    )
    with pytest.raises(RobotError, match="actuators"):
        build_mjmodel(load_robot_dir(folder))


def test_grasp_physics_reach_the_model(loaded: dict[str, tuple[Robot, mujoco.MjModel]]) -> None:
    """[physics], [hand_contact] and actuator forcerange from robot.toml land in MuJoCo."""
    r, m = loaded["panda"]
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == 10.0
    hand = r.hand_links()
    assert {"panda_hand", "panda_leftfinger", "panda_rightfinger"} <= hand
    assert "panda_link7" not in hand
    c = r.definition.hand_contact
    assert c.solref is not None and c.solimp is not None and c.friction is not None
    n = 0
    for g in range(m.ngeom):
        if not m.geom_contype[g]:
            continue
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
        if body in hand:
            n += 1
            assert m.geom_condim[g] == c.condim
            assert np.allclose(m.geom_solref[g], c.solref)
            assert np.allclose(m.geom_solimp[g], c.solimp)
            assert np.allclose(m.geom_friction[g], c.friction)
        elif body == "panda_link7":  # an arm link keeps MuJoCo's defaults
            assert m.geom_condim[g] == 3 and np.allclose(m.geom_solref[g], [0.02, 1.0])
    assert n >= 3
    act = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "panda_finger_joint1")
    assert np.allclose(m.actuator_forcerange[act], [-20.0, 20.0])  # toml, not the URDF's 100
    act = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "panda_joint1")
    assert np.allclose(m.actuator_forcerange[act], [-87.0, 87.0])  # URDF effort


@pytest.mark.parametrize(
    ("snippet", "match"),
    [
        ('[physics]\ncone = "round"\n', "cone"),
        ("[physics]\nimpratio = 0.5\n", "impratio"),
        ("[physics]\nnoslip_iterations = -1\n", "noslip_iterations"),
        ("[physics]\nsubsteps = 2\n", "unknown keys"),
        ("[hand_contact]\ncondim = 5\n", "condim"),
        ("[hand_contact]\nfriction = [1.0, 0.01]\n", "friction"),
        ("[hand_contact]\nfriction = [0.0, 0.01, 0.001]\n", "friction"),
        ("[hand_contact]\nsolref = [0.0, 1.0]\n", "solref"),
        ("[hand_contact]\nsolimp = [0.99, 0.95, 0.001, 0.5, 2.0]\n", "solimp"),
        ("[hand_contact]\nmargin = -0.001\n", "margin"),
    ],
)
def test_bad_grasp_physics_is_a_robot_error(tmp_path: Path, snippet: str, match: str) -> None:
    folder = tmp_path / "bad_physics"
    shutil.copytree(robots.robot_defs_dir() / "panda", folder)
    toml = folder / "robot.toml"
    text = toml.read_text()
    start, end = text.index("[physics]"), text.index("[base]")
    toml.write_text(text[:start] + snippet + "\n" + text[end:])
    with pytest.raises(RobotError, match=match):
        load_robot_dir(folder)
    toml.write_text(text.replace("forcerange = 20.0", "forcerange = -1.0"))
    with pytest.raises(RobotError, match="forcerange"):
        load_robot_dir(folder)


def test_old_hand_kind_dex3_is_read_as_fingertips(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    text = (robots.robot_folder("g1_dex") / "robot.toml").read_text(encoding="utf-8")
    assert 'kind = "fingertips"' in text
    (tmp_path / "robot.toml").write_text(text.replace('"fingertips"', '"dex3"'), encoding="utf-8")
    d = robots.parse_robot_toml("g1_dex", tmp_path)
    assert [h.kind for h in d.hands] == ["fingertips", "fingertips"]
    assert "'dex3' is deprecated: it is now 'fingertips'" in caplog.text
    (tmp_path / "robot.toml").write_text(text.replace('"fingertips"', '"dex5"'), encoding="utf-8")
    with pytest.raises(RobotError, match="kind 'dex5' must be one of"):
        robots.parse_robot_toml("g1_dex", tmp_path)
