"""Export benchmark: prints ONE JSON object (``load_avg_1min`` says how busy the machine was).

Records a few synthetic episodes with the real Recorder (28 joints at 100 Hz, /tf at 20 Hz,
cameras at 15 Hz with moving, textured 320x240 JPEG images, so the AV1 encoder has real work),
then exports them with 1 and with 2 worker processes (and with Ray on a local instance when
``--ray`` is given and ray is installed). Reports per run the wall time, dataset frames per
second, frames per second per worker, and the speed-up from 1 to 2 workers.

"Frames" are dataset frames (30 fps); each carries one image per camera.

Usage: python benchmarks/export.py [--quick] [--episodes N] [--seconds S] [--cameras C] [--ray]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import simplejpeg

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from export_episodes import write_episode
from mirrorlimb.episodes.lerobot import ExportOptions, export

JOINTS = tuple(f"joint_{i}" for i in range(28))


class TexturedImages:
    """A smooth random texture that drifts a few pixels per image, JPEG-encoded."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        base = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
        self.texture = np.kron(base, np.ones((8, 8, 1), dtype=np.uint8))  # 480 x 640

    def __call__(self, index: int, width: int, height: int) -> bytes:
        dy, dx = (3 * index) % 200, (5 * index) % 300
        img = np.ascontiguousarray(self.texture[dy : dy + height, dx : dx + width])
        return bytes(simplejpeg.encode_jpeg(img, quality=85, colorspace="RGB"))


def _run(
    episodes: list[Path], out: Path, threads: int | None = None, workers: int = 1, **kw: Any
) -> dict[str, Any]:
    t = time.perf_counter()
    result = export(episodes, out, ExportOptions(encoder_threads=threads), workers=workers, **kw)
    wall = time.perf_counter() - t
    return {
        "wall_s": round(wall, 2),
        "frames": result.frames,
        "frames_per_s": round(result.frames / wall, 1),
        "frames_per_s_per_worker": round(result.frames / wall / workers, 1),
        "workers": workers,
        # export gives each encoder one thread when several workers run
        "encoder_threads": threads or (1 if workers > 1 or kw.get("use_ray") else "auto"),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2 short episodes")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--cameras", type=int, default=3)
    ap.add_argument("--ray", action="store_true", help="also run with Ray (local, 2 CPUs)")
    args = ap.parse_args()
    n_eps, seconds = (2, 2.0) if args.quick else (args.episodes, args.seconds)
    cams = tuple(["head", "left_wrist", "right_wrist"][: args.cameras])
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        eps = [
            write_episode(
                root / "eps",
                robot="benchbot",
                duration_s=seconds,
                cameras=cams,
                size=(320, 240),
                joints=JOINTS,
                image=TexturedImages(i),
            )
            for i in range(n_eps)
        ]
        record_s = time.perf_counter() - t
        # one worker with one encoder thread is the per-worker rate; --workers 1 itself lets the
        # encoder use every CPU; with 2 workers each encoder has one thread (what export does)
        one = _run(eps, root / "w1", threads=1)
        one_auto = _run(eps, root / "w1auto")
        two = _run(eps, root / "w2", workers=2)
        report: dict[str, Any] = {
            "benchmark": "export",
            "python": platform.python_version(),
            "cpus": len(os.sched_getaffinity(0)),
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "episodes": n_eps,
            "episode_s": seconds,
            "cameras": len(cams),
            "image": "320x240 JPEG, 15 Hz",
            "dataset_fps": 30,
            "recording_s": round(record_s, 2),
            "mcap_mb": round(sum(p.stat().st_size for p in eps) / 1e6, 2),
            "dataset_mb": round(
                sum(p.stat().st_size for p in (root / "w1").rglob("*") if p.is_file()) / 1e6, 2
            ),
            "workers_1": one,
            "workers_1_encoder_auto": one_auto,
            "workers_2": two,
            "speedup_1_to_2_workers": round(one["wall_s"] / two["wall_s"], 2),
            "speedup_vs_one_process_auto_threads": round(one_auto["wall_s"] / two["wall_s"], 2),
        }
        if args.ray:
            import ray

            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
            try:
                ray_run = _run(eps, root / "ray", threads=1, use_ray=True)
                ray_run["workers"] = "ray, 2 CPUs"
                ray_run["frames_per_s_per_worker"] = round(ray_run["frames_per_s"] / 2, 1)
                report["ray_2_cpus"] = ray_run
            finally:
                ray.shutdown()
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
