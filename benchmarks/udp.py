"""UDP hand stream benchmark: prints ONE JSON object.

    python benchmarks/udp.py [--quick]

- ``decode_convert_us``: ``hand_packet.decode_packet`` per packet (authenticate, validate, all
  26 joints to the robot frame), median of repeated timing runs, for both packet kinds.
- ``handle_datagram_us``: the receiver's whole synchronous path per accepted packet (decode,
  replay guard, schema.Hand, hub slot, stats), no socket.
- ``sustained_one_core``: sender and receiver share one asyncio loop (one core) over real
  sockets on 127.0.0.1, in batches of 32 (each batch waits until received): accepted packets/s
  with nothing dropped; the per-packet cost includes the ``sendto``.
- ``flat_out_sender_process``: a sender process blasts pre-encoded packets at the receiver as
  fast as it can; packets/s the receiver accepted while it ran. ``kernel_dropped`` is what the
  socket buffer discarded because the receiver could not keep up (a 60 Hz stream is 120/s).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import socket
import statistics
import sys
import textwrap
import time
import timeit
from collections.abc import Callable

import numpy as np

from mirrorlimb.config import UdpConfig
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.synthetic.hand import PRESETS, hand_joints
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.wire import frames
from mirrorlimb.wire import hand_packet as hp

TOKEN = "bench-token"

SENDER = textwrap.dedent(
    """
    import socket, sys
    import numpy as np
    from mirrorlimb.wire import frames
    from mirrorlimb.synthetic.hand import PRESETS, hand_joints
    from mirrorlimb.wire import hand_packet as hp
    port, n, token = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    key = hp.derive_key(token)
    p, q = hand_joints("right", PRESETS["relaxed"], np.array([0.4, -0.2, 1.0]))
    pu, qu = frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)
    pkts = [hp.encode_mirrorlimb(1, s, s * 16_666_667, pu, qu, hp.ALL_VALID, key) for s in range(n)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    print("ready", flush=True)
    sys.stdin.readline()
    for pkt in pkts:
        sock.sendto(pkt, ("127.0.0.1", port))
    """
)


def time_us(fn: Callable[[], object], number: int, repeat: int) -> dict[str, float]:
    """Per-call time (us): the best run (least disturbed by other load) and the median run."""
    runs = [r / number * 1e6 for r in timeit.repeat(fn, number=number, repeat=repeat)]
    return {"min": round(min(runs), 2), "median": round(statistics.median(runs), 2)}


def bench_decode(quick: bool) -> dict[str, dict[str, float]]:
    key = hp.derive_key(TOKEN)
    p, q = hand_joints("right", PRESETS["relaxed"], np.array([0.4, -0.2, 1.0]))
    pu, qu = frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)
    ml = hp.encode_mirrorlimb(1, 1, 1, pu, qu, hp.ALL_VALID, key)
    legacy = hp.encode_legacy(1, pu, qu)
    n, r = (2000, 7) if quick else (10000, 15)
    return {
        "mirrorlimb_v1": time_us(lambda: hp.decode_packet(ml, key, False), n, r),
        "legacy": time_us(lambda: hp.decode_packet(legacy, key, True), n, r),
    }


def bench_handle(quick: bool) -> float:
    key = hp.derive_key(TOKEN)
    p, q = hand_joints("right", PRESETS["relaxed"], np.array([0.4, -0.2, 1.0]))
    pu, qu = frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)
    n = 3000 if quick else 30000
    pkts = [hp.encode_mirrorlimb(1, s, s * 16_666_667, pu, qu, hp.ALL_VALID, key) for s in range(n)]
    receiver = UdpHandReceiver(UdpConfig(), InputHub(), token=TOKEN)
    addr = ("127.0.0.1", 40000)
    t0 = time.perf_counter()
    for s, pkt in enumerate(pkts):
        receiver.handle_datagram(pkt, addr, 10**12 + s * 16_666_667)
    dt = time.perf_counter() - t0
    assert receiver.accepted == n, receiver.snapshot()
    return round(dt / n * 1e6, 2)


async def bench_sustained(quick: bool) -> dict[str, float | int]:
    n = 20000 if quick else 200000
    hub = InputHub()
    receiver = UdpHandReceiver(UdpConfig(host="127.0.0.1", port=0), hub, token=TOKEN)
    await receiver.start()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", SENDER, str(receiver.port), str(n), TOKEN,
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdin is not None and proc.stdout is not None
    await proc.stdout.readline()  # packets encoded
    proc.stdin.write(b"go\n")
    await proc.stdin.drain()
    while receiver.datagrams == 0:
        await asyncio.sleep(0.001)
    t_first = time.perf_counter()
    first = receiver.accepted
    last_count, t_last = receiver.datagrams, time.perf_counter()
    while True:
        await asyncio.sleep(0.2)
        if receiver.datagrams == last_count:
            break
        last_count, t_last = receiver.datagrams, time.perf_counter()
    await proc.wait()
    await receiver.close()
    accepted = receiver.accepted - first
    seconds = max(t_last - t_first, 1e-9)
    return {
        "sent": n,
        "received": receiver.datagrams,
        "accepted": receiver.accepted,
        "kernel_dropped": n - receiver.datagrams,
        "seconds": round(seconds, 3),
        "packets_per_s": round(accepted / seconds),
    }


async def bench_lockstep(quick: bool) -> dict[str, float | int]:
    """Sender and receiver on one asyncio loop (one core): batches of 32, wait, repeat."""
    n = 10000 if quick else 100000
    key = hp.derive_key(TOKEN)
    p, q = hand_joints("right", PRESETS["relaxed"], np.array([0.4, -0.2, 1.0]))
    pu, qu = frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)
    pkts = [hp.encode_mirrorlimb(1, s, s * 16_666_667, pu, qu, hp.ALL_VALID, key) for s in range(n)]
    receiver = UdpHandReceiver(UdpConfig(host="127.0.0.1", port=0), InputHub(), token=TOKEN)
    await receiver.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ("127.0.0.1", receiver.port)
    t0 = time.perf_counter()
    for i in range(0, n, 32):
        for pkt in pkts[i : i + 32]:
            sock.sendto(pkt, addr)
        target = min(i + 32, n)
        while receiver.datagrams < target:
            await asyncio.sleep(0)
    dt = time.perf_counter() - t0
    sock.close()
    await receiver.close()
    snap = receiver.snapshot()
    return {
        "sent": n,
        "accepted": snap["accepted"],
        "lost": snap["lost"],
        "seconds": round(dt, 3),
        "packets_per_s": round(snap["accepted"] / dt),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (development)")
    args = ap.parse_args()
    out = {
        "benchmark": "udp_hand",
        "quick": args.quick,
        "decode_convert_us": bench_decode(args.quick),
        "target_decode_convert_us": 20.0,
        "handle_datagram_us": bench_handle(args.quick),
        "sustained_one_core": asyncio.run(bench_lockstep(args.quick)),
        "flat_out_sender_process": asyncio.run(bench_sustained(args.quick)),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
