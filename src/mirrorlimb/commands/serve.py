"""``mirrorlimb serve``: run the daemon until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging

from mirrorlimb import config
from mirrorlimb.commands import overrides_from_args, run_loop


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--record",
        action="store_true",
        help="start recording an episode as soon as the daemon runs (it then replays exactly)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


def run(args: argparse.Namespace) -> int:
    from mirrorlimb.daemon import Daemon

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    cfg = config.load(args.config, overrides_from_args(args))
    daemon = Daemon(cfg, viewer=args.viewer, record_on_start=args.record)
    return run_loop(cfg, daemon.run())
