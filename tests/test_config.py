"""Config: defaults valid, TOML round trip, every error names field, value and what is valid."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from mirrorlimb import config
from mirrorlimb.errors import ConfigError


def test_defaults_are_valid() -> None:
    cfg = config.load()
    config.validate(cfg)
    assert cfg.server.port == 8443 and cfg.udp.port == 8090
    assert cfg.control.stale_timeout_ms == 150.0


def test_toml_round_trip() -> None:
    cfg = config.load(overrides={"server.port": 9443, "udp.allow": ["127.0.0.1"]})
    text = config.to_toml(cfg)
    assert config.from_dict(tomllib.loads(text)) == cfg


def test_file_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "ml.toml"
    f.write_text('robot = "panda"\n[gate]\ndelta1_m = 0.002\n[server]\nport = 9000\n')
    cfg = config.load(f, {"server.port": 9001})
    assert cfg.robot == "panda" and cfg.gate.delta1_m == 0.002 and cfg.server.port == 9001
    assert cfg.gate.delta2_m == config.GateConfig().delta2_m


def test_frozen() -> None:
    cfg = config.load()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.server.port = 1  # type: ignore[misc]


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ("[gate]\ndelta1_m = -0.5\n", ["gate.delta1_m", "-0.5", ">= 0.0"]),
        ("[server]\nport = 70000\n", ["server.port", "70000", "<= 65535"]),
        ("[server]\nport = 'x'\n", ["server.port", "'x'", "integer"]),
        ("[gate]\nsmoothing = 'median'\n", ["gate.smoothing", "median", "none, kalman"]),
        ("[gate]\ndelta_m = 1\n", ["gate.delta_m", "valid keys", "delta1_m"]),
        ("[udp]\nlegacy = 1\n", ["udp.legacy", "true or false"]),
        ("[teleop]\nmode_left = 'feet'\n", ["teleop.mode_left", "handle, hand"]),
        ("gate = 3\n", ["gate", "table"]),
        ("nonsense = 1\n", ["nonsense", "valid keys"]),
        ("[udp]\nallow = [1]\n", ["udp.allow", "list of strings"]),
    ],
)
def test_errors_name_field_value_and_valid(tmp_path: Path, text: str, fragments: list[str]) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        config.load(f)
    for frag in fragments:
        assert frag in str(info.value)


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        config.load(tmp_path / "missing.toml")
    f = tmp_path / "x.toml"
    f.write_text("[gate\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(f)


def test_replace_validates() -> None:
    cfg = config.replace(config.load(), gate__delta1_m=0.003)
    assert cfg.gate.delta1_m == 0.003
    with pytest.raises(ConfigError):
        config.replace(cfg, gate__delta1_m=1.0)


def test_every_numeric_field_has_a_range() -> None:
    def walk(obj: object) -> None:
        for f in dataclasses.fields(obj):  # type: ignore[arg-type]
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(v)
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                assert "min" in f.metadata and "max" in f.metadata, f.name
            assert f.metadata.get("doc") or dataclasses.is_dataclass(v), f.name

    walk(config.load())


@pytest.mark.parametrize(("value", "weight"), [(True, 0.0), (False, 0.3)])
def test_old_ik_position_only_is_read_as_orientation_weight(
    value: bool, weight: float, caplog: pytest.LogCaptureFixture
) -> None:
    # files (and recorded episodes) from before position_only lived only in [teleop]
    cfg = config.from_dict({"ik": {"position_only": value}, "teleop": {"position_only": False}})
    assert cfg.ik.orientation_weight == weight
    assert not hasattr(cfg.ik, "position_only")
    assert "ik.orientation_weight = 0" in caplog.text
    with pytest.raises(ConfigError, match=r"ik\.orientation_weight = 0"):
        config.from_dict({"ik": {"position_only": "yes"}})


def test_position_only_is_one_field() -> None:
    data = config.to_dict(config.Config())
    owners = [
        f"{name}.position_only"
        for name, section in data.items()
        if isinstance(section, dict) and "position_only" in section
    ]
    assert owners == ["teleop.position_only"]
