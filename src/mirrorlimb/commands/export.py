"""``mirrorlimb export EPISODE_OR_DIR... --out DIR``: episodes to one LeRobot v3.0 dataset."""

from __future__ import annotations

import argparse
import json
import sys

from mirrorlimb.episodes.lerobot import (
    VIDEO_CODECS,
    EpisodeShard,
    ExportOptions,
    default_workers,
    export,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="EPISODE_OR_DIR", help="MCAP episodes or folders")
    p.add_argument("--out", required=True, metavar="DIR", help="the dataset folder to write")
    p.add_argument("--fps", type=int, default=30, help="dataset frame rate (default 30)")
    p.add_argument(
        "--task",
        metavar="TEXT",
        help="task text for every episode (default: each "
        "episode's own; an episode without one is an error)",
    )
    p.add_argument(
        "--only-success",
        action="store_true",
        help="keep only episodes whose recorded outcome is a success",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help=f"worker processes (default {default_workers()}; 1 = in this process)",
    )
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="convert episodes as Ray tasks (a local Ray, or the cluster at ADDRESS)",
    )
    p.add_argument(
        "--vcodec",
        choices=VIDEO_CODECS,
        default="libsvtav1",
        help="video codec (default libsvtav1: AV1, as LeRobot records)",
    )
    p.add_argument("--no-ee-pose", action="store_true", help="leave out observation.ee_pose")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")


def run(args: argparse.Namespace) -> int:
    options = ExportOptions(
        fps=args.fps,
        task=args.task,
        only_success=args.only_success,
        vcodec=args.vcodec,
        ee_pose=not args.no_ee_pose,
    )

    def progress(done: int, total: int, shard: EpisodeShard) -> None:
        if not args.quiet:
            print(f"[{done}/{total}] {shard.source}: {shard.length} frames", file=sys.stderr)

    result = export(
        args.inputs,
        args.out,
        options,
        workers=args.workers,
        use_ray=args.ray is not None,
        ray_address=args.ray or None,
        overwrite=args.overwrite,
        progress=progress,
    )
    print(json.dumps(result.to_dict(), indent=2))
    return 0
