"""One module per ``mirrorlimb`` subcommand: ``run(args) -> int`` (+ ``add_arguments``)."""

from __future__ import annotations

import argparse
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Dotted config overrides for the shared CLI flags that were given."""
    mapping = {
        "robot": "robot",
        "host": "server.host",
        "port": "server.port",
        "udp_port": "udp.port",
        "token": "server.token",
        "record_dir": "record.dir",
        "udp_legacy": "udp.legacy",
        "cert": "server.cert_file",
        "key": "server.key_file",
    }
    out: dict[str, Any] = {}
    for attr, dotted in mapping.items():
        value = getattr(args, attr, None)
        if value is not None:
            out[dotted] = value
    return out


def run_loop(cfg: Any, main: Coroutine[Any, Any, T]) -> T:
    """Run ``main`` on the event loop ``cfg.server.event_loop`` names (uvloop when installed,
    else asyncio's own, said once in the log)."""
    import asyncio
    import logging

    factory = None
    if cfg.server.event_loop == "uvloop":
        try:
            import uvloop
        except ImportError:
            logging.getLogger(__name__).info("uvloop is not installed: asyncio's event loop")
        else:
            factory = uvloop.new_event_loop
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)
