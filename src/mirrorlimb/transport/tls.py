"""The headset page's TLS certificate: created on first start, renewed when it no longer fits.

WebXR needs a secure context, so the page is served over HTTPS. A headset opens the page by the
machine's LAN address, so the certificate's subjectAltName must hold that address: the most
common setup failure of browser teleoperation is a certificate that lacks the address the
headset uses. :func:`ensure_certificate` therefore lists every address of this machine
(:func:`local_addresses`), and makes a new self-signed certificate whenever one of them (or
``localhost``, ``127.0.0.1``, ``::1``, the host name) is missing from the stored one, or when it
expires within :data:`RENEW_BEFORE`.

Files live in ``<data dir>/tls/`` (``cert.pem``, ``key.pem``, the key with mode 0600); the data
dir is platformdirs' user data dir for "mirrorlimb", or ``$MIRRORLIMB_DATA_DIR``, or an
explicit argument. One's own certificate (e.g. from mkcert) is used as-is via
:func:`load_certificate`.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import ipaddress
import json
import os
import shutil
import socket
import ssl
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import platformdirs
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from mirrorlimb.errors import ConfigError
from mirrorlimb.files import write_bytes_atomic

#: Environment variable that overrides the data directory (tests, portable installs).
DATA_DIR_ENV = "MIRRORLIMB_DATA_DIR"
#: A stored certificate expiring sooner than this is replaced.
RENEW_BEFORE = dt.timedelta(days=30)
#: Lifetime of a generated certificate (browsers cap publicly trusted ones near 398 days).
LIFETIME = dt.timedelta(days=397)
ALWAYS_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1", "::1")
CERT_NAME = "cert.pem"
KEY_NAME = "key.pem"

# Documentation-range addresses: connect() on a UDP socket picks the outgoing interface from the
# routing table without sending anything, which reveals the default-route address.
_PROBE_V4 = ("192.0.2.1", 9)
_PROBE_V6 = ("2001:db8::1", 9)


@dataclass(frozen=True, slots=True)
class CertInfo:
    """A certificate on disk and what a user needs to know about it."""

    path: Path
    key_path: Path
    fingerprint_sha256: str  # colon-separated upper-case hex, as browsers show it
    sans: tuple[str, ...]  # DNS names and IP addresses, in certificate order
    not_after: dt.datetime  # UTC
    self_signed: bool

    def covers(self, host: str) -> bool:
        """True when ``host`` (name or address) is among the subjectAltNames."""
        key = _normalise_host(host)
        return any(_normalise_host(s) == key for s in self.sans)

    def missing(self, hosts: Iterable[str]) -> list[str]:
        """The ``hosts`` the certificate does not cover."""
        return [h for h in hosts if not self.covers(h)]


def data_dir(override: str | Path | None = None) -> Path:
    """The user data directory: ``override``, else ``$MIRRORLIMB_DATA_DIR``, else platformdirs."""
    if override is not None and str(override) != "":
        return Path(override)
    env = os.environ.get(DATA_DIR_ENV, "")
    if env:
        return Path(env)
    return Path(platformdirs.user_data_dir("mirrorlimb", appauthor=False))


def _normalise_host(host: str) -> str:
    text = host.strip().strip("[]")
    try:
        return str(ipaddress.ip_address(text.split("%", 1)[0]))
    except ValueError:
        return text.lower().rstrip(".")


def _usable_ip(text: str) -> str | None:
    try:
        addr = ipaddress.ip_address(text.split("%", 1)[0])
    except ValueError:
        return None
    if addr.is_loopback or addr.is_unspecified or addr.is_multicast or addr.is_link_local:
        return None
    return str(addr)


def _route_address(family: socket.AddressFamily, probe: tuple[str, int]) -> str | None:
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect(probe)  # UDP connect: chooses a route, sends no packet
            return str(s.getsockname()[0])
    except OSError:
        return None


def _ip_command_addresses() -> list[str]:
    ip = shutil.which("ip")
    if ip is None:
        return []
    try:
        out = subprocess.run(
            [ip, "-j", "addr"], capture_output=True, text=True, timeout=3, check=True
        ).stdout
        links = json.loads(out)
    except (OSError, subprocess.SubprocessError, ValueError):
        return []
    found: list[str] = []
    for link in links if isinstance(links, list) else []:
        for info in link.get("addr_info", []) if isinstance(link, dict) else []:
            local = info.get("local") if isinstance(info, dict) else None
            if isinstance(local, str):
                found.append(local)
    return found


def local_addresses() -> list[str]:
    """Every non-loopback, non-link-local IP address of this machine (sorted, unique).

    Sources: the host name's addresses, the default-route address of each family (found with a
    UDP connect that sends nothing) and ``ip -j addr`` when the ``ip`` tool is present.
    """
    candidates: list[str] = []
    with contextlib.suppress(OSError):
        for info in socket.getaddrinfo(socket.gethostname(), None):
            candidates.append(str(info[4][0]))
    for family, probe in ((socket.AF_INET, _PROBE_V4), (socket.AF_INET6, _PROBE_V6)):
        addr = _route_address(family, probe)
        if addr is not None:
            candidates.append(addr)
    candidates.extend(_ip_command_addresses())
    usable = {u for u in (_usable_ip(c) for c in candidates) if u is not None}
    return sorted(usable, key=lambda a: (ipaddress.ip_address(a).version, a))


def required_hosts(extra_hosts: Iterable[str] = ()) -> list[str]:
    """What a generated certificate must cover: loopback, host name, addresses, extras."""
    hosts: list[str] = list(ALWAYS_HOSTS)
    name = socket.gethostname()
    if name:
        hosts.append(name)
    hosts.extend(local_addresses())
    hosts.extend(extra_hosts)
    out: list[str] = []
    seen: set[str] = set()
    for h in hosts:
        key = _normalise_host(h)
        if key and key not in seen:
            seen.add(key)
            out.append(h.strip().strip("[]"))
    return out


def _general_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def generate_certificate(
    cert_path: Path, key_path: Path, hosts: Iterable[str], now: dt.datetime | None = None
) -> CertInfo:
    """Create a self-signed ECDSA P-256 certificate for ``hosts`` (names and addresses)."""
    host_list = list(dict.fromkeys(h for h in hosts if h))
    if not host_list:
        raise ConfigError("a certificate needs at least one host name or address")
    t0 = (now or dt.datetime.now(dt.UTC)) - dt.timedelta(minutes=5)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, f"MirrorLimb {socket.gethostname()}"[:64]),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "MirrorLimb (self-signed)"),
        ]
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(t0)
        .not_valid_after(t0 + LIFETIME)
        .add_extension(
            x509.SubjectAlternativeName([_general_name(h) for h in host_list]), critical=False
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    key_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    write_bytes_atomic(key_path, key_pem, 0o600)
    write_bytes_atomic(cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return load_certificate(cert_path, key_path)


def load_certificate(cert_path: str | Path, key_path: str | Path | None = None) -> CertInfo:
    """Read a PEM certificate; ``ConfigError`` naming the file when it is unreadable."""
    path = Path(cert_path)
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read certificate {path}: {exc}") from None
    sans: list[str] = []
    with contextlib.suppress(x509.ExtensionNotFound):
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        sans.extend(ext.get_values_for_type(x509.DNSName))
        sans.extend(str(a) for a in ext.get_values_for_type(x509.IPAddress))
    digest = cert.fingerprint(hashes.SHA256()).hex().upper()
    return CertInfo(
        path=path,
        key_path=Path(key_path) if key_path is not None else path.with_name(KEY_NAME),
        fingerprint_sha256=":".join(digest[i : i + 2] for i in range(0, len(digest), 2)),
        sans=tuple(sans),
        not_after=cert.not_valid_after_utc,
        self_signed=cert.issuer == cert.subject,
    )


def needs_renewal(info: CertInfo, hosts: Iterable[str], now: dt.datetime | None = None) -> bool:
    """True when ``info`` lacks one of ``hosts`` or expires within :data:`RENEW_BEFORE`."""
    t = now or dt.datetime.now(dt.UTC)
    return bool(info.missing(hosts)) or info.not_after - t < RENEW_BEFORE


def ensure_certificate(
    data_dir_override: str | Path | None = None,
    extra_hosts: Iterable[str] = (),
    now: dt.datetime | None = None,
) -> CertInfo:
    """The generated certificate, created or replaced when missing, stale or incomplete."""
    tls_dir = data_dir(data_dir_override) / "tls"
    cert_path, key_path = tls_dir / CERT_NAME, tls_dir / KEY_NAME
    hosts = required_hosts(extra_hosts)
    if cert_path.exists() and key_path.exists():
        try:
            info = load_certificate(cert_path, key_path)
        except ConfigError:
            info = None
        if info is not None and not needs_renewal(info, hosts, now):
            return info
    return generate_certificate(cert_path, key_path, hosts, now)


def resolve_certificate(
    cert_file: str, key_file: str, data_dir_override: str | Path | None = None
) -> CertInfo:
    """One's own certificate when ``cert_file`` is set (``key_file`` required), else generated."""
    if cert_file or key_file:
        if not (cert_file and key_file):
            raise ConfigError(
                "server.cert_file and server.key_file go together: give both (--cert and --key)"
            )
        info = load_certificate(cert_file, key_file)
        ssl_context(info.path, info.key_path)  # fails early on a key that does not match
        return info
    return ensure_certificate(data_dir_override)


def ssl_context(cert_file: str | Path, key_file: str | Path) -> ssl.SSLContext:
    """A server-side TLS context (TLS 1.2+) for the certificate and key."""
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(cert_file), str(key_file))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(
            f"cannot use certificate {cert_file} with key {key_file}: {exc}"
        ) from None
    return ctx
