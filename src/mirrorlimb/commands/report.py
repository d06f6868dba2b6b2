"""``mirrorlimb report EPISODE --out FILE.html``: a self-contained HTML page of figures."""

from __future__ import annotations

import argparse

from mirrorlimb.commands.info import positive_ms
from mirrorlimb.episodes.survey import DEFAULT_GAP_MS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("episode", metavar="EPISODE", help="an MCAP episode")
    parser.add_argument(
        "--out", metavar="FILE.html", required=True, help="where the report is written"
    )
    parser.add_argument(
        "--allow-torn",
        action="store_true",
        help="report a torn episode (killed recorder) up to its cut instead of refusing",
    )
    parser.add_argument(
        "--gap-ms",
        type=positive_ms,
        default=DEFAULT_GAP_MS,
        metavar="MS",
        help="a pause longer than this in an input stream or the tick is a warning "
        f"(default {DEFAULT_GAP_MS:g})",
    )


def run(args: argparse.Namespace) -> int:
    from mirrorlimb.episodes.report import write_report  # matplotlib only when a report is made

    result = write_report(args.episode, args.out, allow_torn=args.allow_torn, gap_ms=args.gap_ms)
    drawn = sum(1 for f in result.figures if f.has_data)
    print(f"wrote {result.out}: {len(result.figures)} figures ({drawn} with data)")
    for item in result.absent:
        print(f"  absent: {item}")
    for w in result.warnings:
        print(f"  warning: {w['kind']}: {w['detail']}")
    return 0
