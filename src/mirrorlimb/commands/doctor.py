"""``mirrorlimb doctor``: check this machine before a session; each failure says how to fix it.

Checks: the TLS certificate covers every current address of the machine; the HTTPS (TCP) and
hand-stream (UDP) ports are free; MuJoCo renders offscreen with EGL (in a subprocess, so a
crashing GL driver cannot take this command down); the headset page's npm packages are
installed. Exit status 1 when any check fails.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from mirrorlimb import config
from mirrorlimb.commands import overrides_from_args
from mirrorlimb.errors import ConfigError
from mirrorlimb.transport import tls
from mirrorlimb.transport.web import CLIENT_DIR

RENDER_TIMEOUT_S = 120.0
_RENDER_SCRIPT = """
import mujoco
xml = '<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size="0.1"/></worldbody></mujoco>'
model = mujoco.MjModel.from_xml_string(xml)
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
renderer = mujoco.Renderer(model, 32, 32)
renderer.update_scene(data)
image = renderer.render()
assert image.shape == (32, 32, 3), image.shape
renderer.close()
print("ok")
"""
#: Files the page imports from node_modules (socket.io-client always, iwer for ?emulate=1).
PAGE_PACKAGES: dict[str, str] = {
    "socket.io-client": "socket.io-client/dist/socket.io.esm.min.js",
    "iwer": "iwer/build/iwer.module.js",
}


@dataclass(frozen=True, slots=True)
class Check:
    """One check's outcome: ``fix`` tells the user what to do when ``ok`` is False."""

    name: str
    ok: bool
    detail: str
    fix: str = ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data-dir", metavar="DIR", help="data directory (certificate)")
    parser.add_argument("--udp-port", type=int, help="UDP hand-stream port to check")
    parser.add_argument("--port", type=int, help="HTTPS port to check")


def check_certificate(
    cert_file: str, key_file: str, data_dir: str | Path | None, now: dt.datetime | None = None
) -> Check:
    own = bool(cert_file)
    if own:
        try:
            info = tls.load_certificate(cert_file, key_file or None)
        except ConfigError as exc:
            return Check("certificate", False, str(exc), "give a readable PEM file to --cert")
    else:
        path = tls.data_dir(data_dir) / "tls" / tls.CERT_NAME
        if not path.exists():
            return Check(
                "certificate",
                False,
                f"no certificate yet ({path})",
                "run `mirrorlimb cert` (or start `mirrorlimb serve`, which creates it)",
            )
        try:
            info = tls.load_certificate(path)
        except ConfigError as exc:
            return Check("certificate", False, str(exc), "run `mirrorlimb cert --renew`")
    # One's own certificate must cover the addresses a headset can use; a generated one also
    # loopback and the host name (it is renewed whenever any of them is missing).
    hosts = tls.local_addresses() if own else tls.required_hosts()
    missing = info.missing(hosts)
    t = now or dt.datetime.now(dt.UTC)
    if info.not_after <= t:
        return Check(
            "certificate",
            False,
            f"{info.path} expired on {info.not_after:%Y-%m-%d}",
            "make a new one (mkcert) and pass --cert/--key"
            if own
            else "run `mirrorlimb cert --renew`",
        )
    if missing:
        return Check(
            "certificate",
            False,
            f"{info.path} does not cover {', '.join(missing)}",
            f"re-issue it for {' '.join(missing)} (e.g. mkcert) and pass --cert/--key"
            if own
            else "run `mirrorlimb cert` (it renews a certificate missing an address)",
        )
    days = (info.not_after - t).days
    return Check(
        "certificate",
        True,
        f"{info.path} covers {', '.join(info.sans)}; expires in {days} days; "
        f"sha256 {info.fingerprint_sha256[:23]}…",
    )


def check_port(host: str, port: int, kind: int) -> Check:
    proto = "TCP" if kind == socket.SOCK_STREAM else "UDP"
    name = f"{proto} port {port}"
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, kind) as s:
            if kind == socket.SOCK_STREAM:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
    except OSError as exc:
        return Check(
            name,
            False,
            f"cannot bind {host}:{port}: {exc.strerror or exc}",
            "stop the program using it (another mirrorlimb?) or choose another port "
            + ("(--port)" if proto == "TCP" else "(--udp-port)"),
        )
    return Check(name, True, f"{host}:{port} is free")


def check_render(gl: str = "egl", timeout_s: float = RENDER_TIMEOUT_S) -> Check:
    env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl)
    name = f"offscreen rendering ({gl})"
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _RENDER_SCRIPT],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired:
        return Check(name, False, f"no image within {timeout_s:.0f} s", _render_fix(gl))
    if proc.returncode == 0 and proc.stdout.strip().endswith("ok"):
        return Check(name, True, "mujoco.Renderer drew a 32x32 image")
    lines = (proc.stderr or proc.stdout).strip().splitlines()
    return Check(name, False, lines[-1] if lines else f"exit {proc.returncode}", _render_fix(gl))


def _render_fix(gl: str) -> str:
    if gl == "egl":
        return (
            "install EGL (Debian: apt-get install libegl1 libgles2 libgl1), or use software "
            "rendering: apt-get install libosmesa6 and set MUJOCO_GL=osmesa"
        )
    return "install libosmesa6 (Debian) or use EGL (libegl1 libgles2)"


def check_page_packages(client_dir: Path = CLIENT_DIR) -> Check:
    missing = [
        name
        for name, rel in PAGE_PACKAGES.items()
        if not (client_dir / "node_modules" / rel).is_file()
    ]
    if missing:
        return Check(
            "page packages",
            False,
            f"missing in {client_dir / 'node_modules'}: {', '.join(missing)}",
            "run `npm ci` in webxr_client/ (scripts/setup does it)",
        )
    return Check("page packages", True, ", ".join(PAGE_PACKAGES) + " installed")


def run_checks(args: argparse.Namespace) -> list[Check]:
    cfg = config.load(args.config, overrides_from_args(args))
    tcp_port = args.port if getattr(args, "port", None) is not None else cfg.server.port
    udp_port = args.udp_port if getattr(args, "udp_port", None) is not None else cfg.udp.port
    checks = [
        check_certificate(
            cfg.server.cert_file, cfg.server.key_file, getattr(args, "data_dir", None)
        ),
        check_port(cfg.server.host, tcp_port, socket.SOCK_STREAM),
        check_port(cfg.udp.host, udp_port, socket.SOCK_DGRAM),
    ]
    render = check_render("egl")
    if not render.ok:
        alt = check_render("osmesa")
        if alt.ok:
            render = Check(
                render.name, False, render.detail, "osmesa works here: set MUJOCO_GL=osmesa"
            )
    checks.append(render)
    checks.append(check_page_packages())
    return checks


def run(args: argparse.Namespace) -> int:
    checks = run_checks(args)
    for c in checks:
        print(f"[{' ok ' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
        if not c.ok and c.fix:
            print(f"       fix: {c.fix}")
    failed = sum(not c.ok for c in checks)
    print("all checks passed" if not failed else f"{failed} check(s) failed")
    return 0 if not failed else 1
