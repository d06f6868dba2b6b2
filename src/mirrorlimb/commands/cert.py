"""``mirrorlimb cert``: show the headset page's TLS certificate (creating it if needed).

Prints the certificate and key paths, the SHA-256 fingerprint (compare it with what the
headset's browser shows before accepting the certificate), the names and addresses it covers,
its expiry, and any current address of this machine it does not cover.
"""

from __future__ import annotations

import argparse
import datetime as dt

from mirrorlimb import config
from mirrorlimb.commands import overrides_from_args
from mirrorlimb.transport import tls


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data-dir",
        metavar="DIR",
        help=f"where the generated certificate lives (default: ${tls.DATA_DIR_ENV} or the "
        "user data directory)",
    )
    parser.add_argument(
        "--renew", action="store_true", help="replace the generated certificate with a new one"
    )


def format_info(info: tls.CertInfo, now: dt.datetime | None = None) -> str:
    """The human-readable description of a certificate."""
    t = now or dt.datetime.now(dt.UTC)
    days = (info.not_after - t).total_seconds() / 86400
    lines = [
        f"certificate: {info.path}",
        f"key:         {info.key_path}",
        f"sha256:      {info.fingerprint_sha256}",
        f"expires:     {info.not_after:%Y-%m-%d %H:%M} UTC ({days:.0f} days)",
        f"names:       {', '.join(info.sans) or '(none)'}",
        f"self-signed: {'yes' if info.self_signed else 'no'}",
    ]
    missing = info.missing(tls.required_hosts() if info.self_signed else tls.local_addresses())
    if missing:
        lines.append(f"NOT COVERED: {', '.join(missing)} (a headset using these will refuse it)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    cfg = config.load(args.config, overrides_from_args(args))
    data_dir = getattr(args, "data_dir", None)
    if cfg.server.cert_file:
        info = tls.load_certificate(cfg.server.cert_file, cfg.server.key_file or None)
    else:
        if getattr(args, "renew", False):
            d = tls.data_dir(data_dir) / "tls"
            d.mkdir(parents=True, exist_ok=True)
            info = tls.generate_certificate(
                d / tls.CERT_NAME, d / tls.KEY_NAME, tls.required_hosts()
            )
        else:
            info = tls.ensure_certificate(data_dir)
    print(format_info(info))
    return 0
