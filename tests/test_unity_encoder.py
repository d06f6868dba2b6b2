"""The Unity sender's pure C# encoder, compiled with Mono's mcs, against the golden packets."""

from __future__ import annotations

import asyncio
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mirrorlimb.config import UdpConfig
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.wire import hand_packet as hp
from support import require_executable

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
UNITY = ROOT / "unity_udp_sender"
ENCODER = UNITY / "Assets" / "MirrorLimb" / "Encoder" / "MirrorLimbPacketEncoder.cs"
SENDER = UNITY / "Assets" / "MirrorLimb" / "Sender" / "MirrorLimbHandSender.cs"
DRIVER = UNITY / "Tests" / "EncoderGoldenDriver.cs"
STUBS = UNITY / "Tests" / "UnityApiStubs.cs"
LOOP_DRIVER = UNITY / "Tests" / "SenderLoopDriver.cs"
NAMES = ("mirrorlimb_v1_right", "mirrorlimb_v1_left_partial", "legacy_left")

pytestmark = pytest.mark.mono


def _compile(
    tmp_path_factory: pytest.TempPathFactory, name: str, *sources: Path
) -> tuple[str, Path]:
    """mcs-compile ``sources`` into ``name``.exe (warnings are errors); (mono, the exe)."""
    mcs = require_executable("mcs")
    mono = require_executable("mono")
    out = tmp_path_factory.mktemp(name) / f"{name}.exe"
    res = subprocess.run(
        [mcs, "-warnaserror+", f"-out:{out}", *map(str, sources)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return mono, out


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    return _compile(tmp_path_factory, "EncoderGoldenDriver", ENCODER, DRIVER)


def run_driver(driver: tuple[str, Path], inputs: Path, output: Path) -> bytes:
    mono, exe = driver
    res = subprocess.run(
        [mono, str(exe), str(inputs), str(output)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return output.read_bytes()


@pytest.mark.parametrize("name", NAMES)
def test_csharp_encoder_matches_golden(driver: tuple[str, Path], tmp_path: Path, name: str) -> None:
    produced = run_driver(driver, GOLDEN / f"{name}.txt", tmp_path / f"{name}.bin")
    assert produced == (GOLDEN / f"{name}.bin").read_bytes()


def test_csharp_packet_decodes_in_python(driver: tuple[str, Path], tmp_path: Path) -> None:
    """A changed input (another sequence number and token) still round-trips C# -> Python."""
    text = (GOLDEN / "mirrorlimb_v1_right.txt").read_text(encoding="utf-8")
    text = text.replace("seq 42\n", "seq 43\n").replace("token ", "token x")
    src = tmp_path / "changed.txt"
    src.write_text(text, encoding="utf-8")
    token = next(line[6:] for line in text.splitlines() if line.startswith("token "))
    produced = run_driver(driver, src, tmp_path / "changed.bin")
    assert produced != (GOLDEN / "mirrorlimb_v1_right.bin").read_bytes()
    pkt = hp.decode_packet(produced, hp.derive_key(token), legacy_ok=False)
    assert pkt.seq == 43 and pkt.hand_id == 1 and pkt.sender_ns == 1_234_567_890_123


@pytest.fixture(scope="module")
def sender_loop(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    """The MonoBehaviour compiled against API stubs, with a driver that fakes the subsystem."""
    return _compile(tmp_path_factory, "SenderLoopDriver", ENCODER, SENDER, STUBS, LOOP_DRIVER)


async def test_unity_sender_streams_both_hands_in_openxr_order(
    sender_loop: tuple[str, Path],
) -> None:
    """The sender's own thread, encoder and joint map, into the real receiver on loopback."""
    mono, exe = sender_loop
    hub = InputHub()
    receiver = UdpHandReceiver(UdpConfig(host="127.0.0.1", port=0), hub, token="unity-tok")
    await receiver.start()
    try:
        proc = await asyncio.create_subprocess_exec(
            mono, str(exe), "127.0.0.1", str(receiver.port), "unity-tok", "1.5",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
        )  # fmt: skip
        out, _ = await asyncio.wait_for(proc.communicate(), timeout=60)
        assert proc.returncode == 0, out.decode(errors="replace")
        await asyncio.sleep(0.05)
    finally:
        await receiver.close()
    snap = receiver.snapshot()
    assert snap["dropped"] == 0 and snap["lost"] == 0, snap
    assert snap["accepted"] >= 40, snap  # ~90 at 60 Hz for 1.5 s; a loaded CI box may be slower
    # Unity joint ids in OpenXR order: Palm (2), Wrist (1), then ThumbMetacarpal (3) .. (26).
    expected_ids = np.array([2, 1, *range(3, 27)], dtype=np.float64)
    for hand_id, side in enumerate(("left", "right")):
        sample = hub.hand[side].get()
        assert sample is not None, side
        pos = sample.frame.joint_positions  # robot (x, y, z) = unity (z, -x, y)
        np.testing.assert_array_equal(pos[:, 1], -expected_ids)
        np.testing.assert_array_equal(pos[:, 2], float(hand_id))
        np.testing.assert_array_equal(sample.frame.joint_orientations_xyzw, [[0, 0, 0, 1]] * 26)
        assert sample.seq > 20
