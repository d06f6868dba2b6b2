"""The ``mirrorlimb`` command.

Each subcommand lives in ``mirrorlimb.commands.<name>`` as ``run(args) -> int`` (and optionally
``add_arguments(parser)`` for options beyond the shared ones defined here). A subcommand whose
module is not there yet says so and exits 2: never a pretend success.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from mirrorlimb import __version__
from mirrorlimb.errors import MirrorlimbError

SUBCOMMANDS: dict[str, str] = {
    "serve": "run the daemon: headset page, UDP hand stream, control loop, recorder",
    "demo": "run the whole pipeline with a synthetic operator (no headset needed)",
    "replay": "re-run a recorded episode through the pipeline (--check compares commands)",
    "info": "summarise a recorded episode, or a folder of them",
    "report": "write an HTML report with figures of a recorded episode",
    "export": "export episodes to one LeRobot v3.0 dataset (parquet + AV1 video)",
    "cert": "show (and create if needed) the TLS certificate the headset page uses",
    "doctor": "check this machine: certificate, ports, offscreen rendering, page packages",
    "robots": "list the robot definitions",
    "config": "print the effective configuration as TOML",
    "pair": "print a new pairing code of the running daemon (type it on the headset page)",
}


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML configuration file")


def _add_serve_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", help="robot definition (see `mirrorlimb robots`)")
    p.add_argument("--host", help="address to listen on (default 0.0.0.0)")
    p.add_argument("--port", type=int, help="HTTPS port (default 8443)")
    p.add_argument("--udp-port", type=int, help="UDP hand-stream port (default 8090)")
    p.add_argument("--token", help="shared secret (default: random per start)")
    p.add_argument("--record-dir", metavar="DIR", help="where episodes are written")
    p.add_argument(
        "--udp-legacy",
        action="store_true",
        default=None,
        help="also accept RealMirror's unauthenticated 729-byte packets",
    )
    p.add_argument("--cert", metavar="PEM", help="use this certificate instead of the generated")
    p.add_argument("--key", metavar="PEM", help="private key for --cert")
    p.add_argument("--viewer", action="store_true", help="open MuJoCo's viewer (needs a display)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mirrorlimb",
        description="Teleoperate robot arms with dexterous hands from an XR headset.",
    )
    parser.add_argument("--version", action="version", version=f"mirrorlimb {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, text in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=text, description=text)
        if name in ("serve", "demo", "config", "doctor", "cert"):
            _add_config(p)
        if name in ("serve", "config"):
            _add_serve_options(p)
        if name == "demo":
            p.add_argument("--robot", help="robot definition (default g1_dex)")
            p.add_argument("--record-dir", metavar="DIR", help="where the episode is written")
        if name == "replay":
            p.add_argument("file", metavar="FILE", help="an MCAP episode")
            p.add_argument("--out", metavar="NEW.mcap", help="write the replayed episode here")
            p.add_argument(
                "--check",
                action="store_true",
                help="compare replayed commands with the recorded ones",
            )
        if name == "info":
            p.add_argument("file", metavar="FILE|DIR", help="an MCAP episode, or a folder of them")
        if name == "cert":
            p.add_argument("--cert", metavar="PEM", help="inspect this certificate instead")
        module = _command_module(name)
        add = getattr(module, "add_arguments", None)
        if add is not None:
            add(p)
    return parser


def _command_module(name: str) -> Any:
    return importlib.import_module(f"mirrorlimb.commands.{name}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    module = _command_module(args.command)
    try:
        return int(module.run(args))
    except MirrorlimbError as exc:
        print(f"mirrorlimb {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
