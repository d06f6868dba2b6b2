"""The Unity sender's pure C# encoder, compiled with Mono's mcs, against the golden packets."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from mirrorlimb.transport import hand_packet as hp
from support import require_executable

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
ENCODER = ROOT / "unity_udp_sender" / "Assets" / "MirrorLimb" / "MirrorLimbPacketEncoder.cs"
DRIVER = ROOT / "unity_udp_sender" / "Tests" / "EncoderGoldenDriver.cs"
NAMES = ("mirrorlimb_v1_right", "mirrorlimb_v1_left_partial", "legacy_left")

pytestmark = pytest.mark.mono


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    mcs = require_executable("mcs")
    mono = require_executable("mono")
    out = tmp_path_factory.mktemp("csharp") / "EncoderGoldenDriver.exe"
    res = subprocess.run(
        [mcs, "-warnaserror+", f"-out:{out}", str(ENCODER), str(DRIVER)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return mono, out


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
