"""The `mirrorlimb` command: help, version, config printing, every subcommand present."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

from mirrorlimb import __version__, cli, config


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mirrorlimb.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_help_lists_subcommands() -> None:
    out = run("--help")
    assert out.returncode == 0
    for name in cli.SUBCOMMANDS:
        assert name in out.stdout


@pytest.mark.parametrize("name", list(cli.SUBCOMMANDS))
def test_each_subcommand_has_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main([name, "--help"])
    assert info.value.code == 0
    assert "usage: mirrorlimb " + name in capsys.readouterr().out


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert __version__ in capsys.readouterr().out


def test_config_prints_effective_toml(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["config", "--port", "9444", "--udp-legacy"]) == 0
    data = tomllib.loads(capsys.readouterr().out)
    cfg = config.from_dict(data)
    assert cfg.server.port == 9444 and cfg.udp.legacy is True


def test_config_error_is_reported_not_raised(
    tmp_path: object, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["config", "--port", "99999"]) == 1
    assert "server.port" in capsys.readouterr().err


def test_every_subcommand_is_a_module_with_run() -> None:
    for name in cli.SUBCOMMANDS:
        module = cli._command_module(name)
        assert callable(getattr(module, "run", None)), name


def test_unknown_subcommand_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["no-such-command"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_serve_and_demo_run_on_the_configured_event_loop() -> None:
    import asyncio

    from mirrorlimb.commands import run_loop

    async def loop_module() -> str:
        return type(asyncio.get_running_loop()).__module__

    uv = run_loop(config.load(overrides={"server.event_loop": "uvloop"}), loop_module())
    assert uv.startswith("uvloop")  # a dependency: installed with the package
    plain = run_loop(config.load(overrides={"server.event_loop": "asyncio"}), loop_module())
    assert plain.startswith("asyncio")
