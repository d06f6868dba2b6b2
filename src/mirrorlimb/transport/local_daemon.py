"""How ``mirrorlimb pair`` reaches the daemon running on this machine.

``serve`` writes ``<data dir>/run/daemon-<port>.json`` (mode 0600, like the TLS key beside it):
its port, token, process id and certificate fingerprint; it removes the file on shutdown. A
file whose process is gone is ignored. ``pair`` reads it and calls ``POST /api/pair/new`` on
``127.0.0.1:<port>`` with the token, trusting exactly the certificate whose fingerprint the file
names (so a user certificate not covering 127.0.0.1 works too).
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import json
import os
import ssl
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mirrorlimb.errors import MirrorlimbError
from mirrorlimb.files import write_bytes_atomic
from mirrorlimb.transport import tls

RUN_DIR = "run"


@dataclass(frozen=True, slots=True)
class DaemonAccess:
    port: int
    token: str
    pid: int
    fingerprint_sha256: str  # colon-separated upper-case hex (tls.CertInfo)


def access_path(port: int, data_dir: str | Path | None = None) -> Path:
    return tls.data_dir(data_dir) / RUN_DIR / f"daemon-{port}.json"


def write_access(access: DaemonAccess, data_dir: str | Path | None = None) -> Path:
    """Write the access file of a daemon (0600 from creation on); returns its path."""
    path = access_path(access.port, data_dir)
    write_bytes_atomic(path, json.dumps(asdict(access)).encode(), 0o600)
    return path


def remove_access(path: Path) -> None:
    """Remove an access file (idempotent)."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read(path: Path) -> DaemonAccess | None:
    try:
        doc = json.loads(path.read_text())
        access = DaemonAccess(
            port=int(doc["port"]),
            token=str(doc["token"]),
            pid=int(doc["pid"]),
            fingerprint_sha256=str(doc["fingerprint_sha256"]),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return access if _alive(access.pid) else None


def find_access(port: int | None = None, data_dir: str | Path | None = None) -> DaemonAccess:
    """The running daemon on ``port``, or the only running one; MirrorlimbError otherwise."""
    run = tls.data_dir(data_dir) / RUN_DIR
    if port is not None:
        found = _read(access_path(port, data_dir))
        if found is None:
            raise MirrorlimbError(
                f"no running daemon on port {port} found in {run} "
                "(is `mirrorlimb serve` running as this user? else give --token)"
            )
        return found
    running = [a for a in map(_read, sorted(run.glob("daemon-*.json"))) if a is not None]
    if not running:
        raise MirrorlimbError(
            f"no running daemon found in {run} (start `mirrorlimb serve`, or give --port and "
            "--token)"
        )
    if len(running) > 1:
        ports = ", ".join(str(a.port) for a in running)
        raise MirrorlimbError(
            f"several daemons are running (ports {ports}): choose one with --port"
        )
    return running[0]


def _fingerprint(der: bytes) -> str:
    digest = hashlib.sha256(der).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


def request_new_code(
    port: int,
    token: str,
    *,
    fingerprint_sha256: str | None = None,
    host: str = "127.0.0.1",
    timeout_s: float = 10.0,
) -> dict[str, Any]:
    """``POST /api/pair/new`` on the daemon: ``{"code": "123456", "expires_in_s": 300}``.

    With ``fingerprint_sha256`` the server's certificate must be exactly that one; without it,
    the certificate is not checked (the connection is to this machine).
    """
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    conn = http.client.HTTPSConnection(host, port, timeout=timeout_s, context=ctx)
    try:
        try:
            conn.connect()
        except OSError as exc:
            raise MirrorlimbError(f"cannot reach the daemon at {host}:{port}: {exc}") from None
        if fingerprint_sha256 is not None:
            assert conn.sock is not None
            der = conn.sock.getpeercert(binary_form=True) or b""
            if _fingerprint(der) != fingerprint_sha256:
                raise MirrorlimbError(
                    f"the server on {host}:{port} is not the daemon that wrote the access file "
                    "(certificate fingerprint differs)"
                )
        conn.request("POST", "/api/pair/new", headers={"Authorization": f"Bearer {token}"})
        response = conn.getresponse()
        body = response.read()
    except (OSError, http.client.HTTPException) as exc:
        raise MirrorlimbError(f"pairing request to {host}:{port} failed: {exc}") from None
    finally:
        conn.close()
    try:
        doc = json.loads(body)
    except ValueError:
        doc = {}
    if response.status != 200 or not isinstance(doc, dict) or "code" not in doc:
        error = doc.get("error") if isinstance(doc, dict) else None
        raise MirrorlimbError(
            f"the daemon refused a new pairing code: HTTP {response.status} {error or ''}".strip()
        )
    return doc
