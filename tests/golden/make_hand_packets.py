"""Regenerate the golden hand packets: ``python tests/golden/make_hand_packets.py``.

Each vector is a pair: ``NAME.txt`` (the encoder inputs, floats as exact float32 bit patterns,
read by the Python tests and by the C# test driver) and ``NAME.bin`` (the packet bytes). The
files are committed; regenerate only on a deliberate format change (then bump the version).

Input file format, one item per line::

    kind mirrorlimb|legacy
    hand 0|1
    seq <uint64>          (mirrorlimb only)
    t_ns <uint64>         (mirrorlimb only)
    mask <uint32>         (mirrorlimb only)
    token <utf-8 text>    (mirrorlimb only)
    joint <8 hex digits> x 7   (26 lines: px py pz qx qy qz qw as float32 bits, Unity frame)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mirrorlimb.geometry import xyzw_from_rotvec
from mirrorlimb.synthetic.hand import PRESETS, hand_joints
from mirrorlimb.wire import frames, hand_packet

HERE = Path(__file__).resolve().parent
TOKEN = "golden-token-\u00e9"  # non-ASCII on purpose: the key derivation encodes UTF-8

VECTORS = {
    # name: (kind, hand, preset, seq, t_ns, invalid joints, wrist pos, wrist rotvec)
    "mirrorlimb_v1_right": (
        "mirrorlimb", 1, "relaxed", 42, 1_234_567_890_123, (), (0.4, -0.2, 1.0), (0.1, 0.2, 0.3)
    ),
    "mirrorlimb_v1_left_partial": (
        "mirrorlimb", 0, "pinch", (1 << 32) + 7, (1 << 60) + 12345, (0, 3, 8, 22),
        (0.3, 0.25, 0.9), (-0.3, 0.1, 1.2),
    ),
    "legacy_left": ("legacy", 0, "fist", 0, 0, (), (0.35, 0.2, 0.95), (0.0, 0.0, 0.5)),
}  # fmt: skip


def joints_unity(
    preset: str, hand: int, pos: tuple[float, ...], rotvec: tuple[float, ...]
) -> np.ndarray:
    side = "left" if hand == 0 else "right"
    p, q = hand_joints(side, PRESETS[preset], np.array(pos), xyzw_from_rotvec(np.array(rotvec)))
    rows = np.concatenate(
        [frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)], axis=1
    )
    return rows.astype("<f4")


def main() -> None:
    key = hand_packet.derive_key(TOKEN)
    for name, (kind, hand, preset, seq, t_ns, invalid, pos, rotvec) in VECTORS.items():
        rows = joints_unity(preset, hand, pos, rotvec)
        mask = hand_packet.ALL_VALID
        for j in invalid:
            rows[j] = 0.0  # what a sender writes for a joint it has no pose for
            mask &= ~(1 << j)
        lines = [f"kind {kind}", f"hand {hand}"]
        if kind == "mirrorlimb":
            lines += [f"seq {seq}", f"t_ns {t_ns}", f"mask {mask}", f"token {TOKEN}"]
            data = hand_packet.encode_mirrorlimb(
                hand, seq, t_ns, rows[:, :3], rows[:, 3:], mask, key
            )
        else:
            data = hand_packet.encode_legacy(hand, rows[:, :3], rows[:, 3:])
        bits = rows.view("<u4")
        lines += ["joint " + " ".join(f"{int(b):08x}" for b in row) for row in bits]
        (HERE / f"{name}.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        (HERE / f"{name}.bin").write_bytes(data)
        print(name, len(data), "bytes")


if __name__ == "__main__":
    main()
