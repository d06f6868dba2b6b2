"""transport.tls (certificate lifecycle) and the `cert` / `doctor` commands."""

from __future__ import annotations

import datetime as dt
import ipaddress
import socket
import ssl
import stat
from pathlib import Path

import pytest

from mirrorlimb.cli import main
from mirrorlimb.commands import doctor
from mirrorlimb.errors import ConfigError
from mirrorlimb.transport import tls


def test_local_addresses_are_real_non_loopback_ips() -> None:
    addrs = tls.local_addresses()
    for a in addrs:
        ip = ipaddress.ip_address(a)
        assert not ip.is_loopback and not ip.is_link_local and not ip.is_unspecified
    assert addrs == sorted(set(addrs), key=lambda a: (ipaddress.ip_address(a).version, a))


def test_generated_certificate_covers_this_machine(tmp_path: Path) -> None:
    info = tls.ensure_certificate(tmp_path)
    assert info.path == tmp_path / "tls" / "cert.pem"
    assert stat.S_IMODE(info.key_path.stat().st_mode) == 0o600
    for host in ("localhost", "127.0.0.1", "::1", socket.gethostname(), *tls.local_addresses()):
        assert info.covers(host), host
    assert info.covers("[::1]") and info.covers("LOCALHOST")
    assert not info.covers("10.255.255.254")
    assert info.self_signed
    assert len(info.fingerprint_sha256.split(":")) == 32
    assert info.not_after - dt.datetime.now(dt.UTC) > dt.timedelta(days=300)
    # Kept while it fits.
    again = tls.ensure_certificate(tmp_path)
    assert again.fingerprint_sha256 == info.fingerprint_sha256


def test_renewed_when_an_address_is_missing(tmp_path: Path) -> None:
    first = tls.ensure_certificate(tmp_path)
    second = tls.ensure_certificate(tmp_path, extra_hosts=["10.99.0.7", "robot.lan"])
    assert second.fingerprint_sha256 != first.fingerprint_sha256
    assert second.covers("10.99.0.7") and second.covers("robot.lan")
    assert stat.S_IMODE(second.key_path.stat().st_mode) == 0o600


def test_renewed_when_expiry_is_near(tmp_path: Path) -> None:
    first = tls.ensure_certificate(tmp_path)
    nearly = first.not_after - dt.timedelta(days=29)
    renewed = tls.ensure_certificate(tmp_path, now=nearly)
    assert renewed.fingerprint_sha256 != first.fingerprint_sha256
    assert renewed.not_after > first.not_after
    kept = tls.ensure_certificate(tmp_path, now=first.not_after - dt.timedelta(days=31))
    assert kept.fingerprint_sha256 == renewed.fingerprint_sha256


def test_data_dir_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(tls.DATA_DIR_ENV, str(tmp_path / "env"))
    assert tls.data_dir() == tmp_path / "env"
    assert tls.data_dir(tmp_path / "arg") == tmp_path / "arg"
    assert tls.ensure_certificate().path.is_relative_to(tmp_path / "env")


def test_own_certificate(tmp_path: Path) -> None:
    own = tls.generate_certificate(tmp_path / "mine.pem", tmp_path / "mine-key.pem", ["robot.lan"])
    info = tls.resolve_certificate(str(own.path), str(own.key_path))
    assert info.sans == ("robot.lan",)
    with pytest.raises(ConfigError, match="go together"):
        tls.resolve_certificate(str(own.path), "")
    other = tls.generate_certificate(tmp_path / "o.pem", tmp_path / "o-key.pem", ["x.lan"])
    with pytest.raises(ConfigError, match="cannot use certificate"):
        tls.resolve_certificate(str(own.path), str(other.key_path))
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(ConfigError, match=r"junk\.pem"):
        tls.load_certificate(tmp_path / "junk.pem")


def test_server_context_completes_a_handshake_on_loopback(tmp_path: Path) -> None:
    info = tls.ensure_certificate(tmp_path)
    server_ctx = tls.ssl_context(info.path, info.key_path)
    client_ctx = ssl.create_default_context(cafile=str(info.path))
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = listener.getsockname()[1]
        client = socket.create_connection(("127.0.0.1", port))
        conn, _ = listener.accept()
        client.setblocking(False)
        conn.setblocking(False)
        c = client_ctx.wrap_socket(
            client, server_hostname="127.0.0.1", do_handshake_on_connect=False
        )
        s = server_ctx.wrap_socket(conn, server_side=True, do_handshake_on_connect=False)
        done = {"c": False, "s": False}
        for _ in range(200):
            for key, sock in (("c", c), ("s", s)):
                if not done[key]:
                    try:
                        sock.do_handshake()
                        done[key] = True
                    except (ssl.SSLWantReadError, ssl.SSLWantWriteError):
                        pass
            if all(done.values()):
                break
        assert all(done.values())
        c.close()
        s.close()


def test_cert_command_prints_fingerprint_and_names(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["cert", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    info = tls.load_certificate(tmp_path / "tls" / "cert.pem")
    assert info.fingerprint_sha256 in out and "127.0.0.1" in out and "NOT COVERED" not in out
    assert main(["cert", "--cert", str(info.path)]) == 0
    assert info.fingerprint_sha256 in capsys.readouterr().out


def test_doctor_certificate_check(tmp_path: Path) -> None:
    missing = doctor.check_certificate("", "", tmp_path)
    assert not missing.ok and "mirrorlimb cert" in missing.fix
    tls.ensure_certificate(tmp_path)
    assert doctor.check_certificate("", "", tmp_path).ok
    narrow = tls.generate_certificate(tmp_path / "n.pem", tmp_path / "n-key.pem", ["localhost"])
    result = doctor.check_certificate(str(narrow.path), str(narrow.key_path), None)
    if tls.local_addresses():
        assert not result.ok and "does not cover" in result.detail and result.fix
    expired = doctor.check_certificate(
        "", "", tmp_path, now=dt.datetime.now(dt.UTC) + dt.timedelta(days=800)
    )
    assert not expired.ok and "expired" in expired.detail


def test_doctor_port_checks() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        taken = doctor.check_port("127.0.0.1", port, socket.SOCK_STREAM)
        assert not taken.ok and "--port" in taken.fix
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy_udp:
        busy_udp.bind(("127.0.0.1", 0))
        uport = busy_udp.getsockname()[1]
        taken_udp = doctor.check_port("127.0.0.1", uport, socket.SOCK_DGRAM)
        assert not taken_udp.ok and "--udp-port" in taken_udp.fix
    assert doctor.check_port("127.0.0.1", 0, socket.SOCK_STREAM).ok


def test_doctor_page_packages(tmp_path: Path) -> None:
    result = doctor.check_page_packages(tmp_path)
    assert not result.ok and "npm ci" in result.fix
    assert "socket.io-client" in result.detail and "iwer" in result.detail
