"""``mirrorlimb config``: print the effective configuration as TOML."""

from __future__ import annotations

import argparse

from mirrorlimb import config
from mirrorlimb.commands import overrides_from_args


def run(args: argparse.Namespace) -> int:
    cfg = config.load(args.config, overrides_from_args(args))
    print(config.to_toml(cfg), end="")
    return 0
