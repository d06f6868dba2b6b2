"""``mirrorlimb replay FILE [--out NEW.mcap] [--check]``."""

from __future__ import annotations

import argparse
import json
import sys

from mirrorlimb.episodes.replay import DEFAULT_TOLERANCE_RAD, format_diff, replay


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tolerance",
        type=float,
        default=DEFAULT_TOLERANCE_RAD,
        metavar="RAD",
        help=f"largest joint difference --check accepts (default {DEFAULT_TOLERANCE_RAD:g} rad)",
    )


def run(args: argparse.Namespace) -> int:
    result = replay(args.file, out=args.out, check=args.check, tolerance_rad=args.tolerance)
    print(json.dumps(result.to_dict(), indent=2))
    if args.check and not result.ok:
        print(format_diff(result), file=sys.stderr)
        return 1
    if args.check:
        print(
            f"check passed: {result.ticks} ticks, commands identical within {args.tolerance:g} rad",
            file=sys.stderr,
        )
    return 0
