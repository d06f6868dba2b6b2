"""``mirrorlimb pair``: print a fresh pairing code of the daemon running on this machine.

The daemon is found through its access file (:mod:`mirrorlimb.transport.local_daemon`:
``<data dir>/run/daemon-<port>.json``, mode 0600, written by ``serve``); ``--port`` picks one of
several, ``--token`` skips the file (then the certificate is not pinned: the request goes to
this machine's loopback). The new code replaces the previous one.
"""

from __future__ import annotations

import argparse

from mirrorlimb.transport import local_daemon, tls


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, help="the daemon's HTTPS port (default: the running one)")
    p.add_argument("--token", help="the daemon's token (default: read from its access file)")
    p.add_argument(
        "--data-dir",
        metavar="DIR",
        help=f"where the access file lives (default: ${tls.DATA_DIR_ENV} or the user data "
        "directory)",
    )


def run(args: argparse.Namespace) -> int:
    if args.token:
        port = args.port if args.port is not None else 8443
        doc = local_daemon.request_new_code(port, args.token)
    else:
        access = local_daemon.find_access(args.port, args.data_dir)
        doc = local_daemon.request_new_code(
            access.port, access.token, fingerprint_sha256=access.fingerprint_sha256
        )
    code = str(doc["code"])
    minutes = int(doc.get("expires_in_s", 300)) // 60
    print(
        f"pairing code: {code[:3]} {code[3:]} (valid {minutes} minutes, once; "
        "the previous code no longer works)"
    )
    return 0
