"""One module per ``mirrorlimb`` subcommand: ``run(args) -> int`` (+ ``add_arguments``)."""

from __future__ import annotations

import argparse
from typing import Any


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
