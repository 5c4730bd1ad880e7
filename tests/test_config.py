"""Strict YAML -> frozen dataclass loading: unknown keys, types and ranges name the key."""
from __future__ import annotations

import dataclasses
from typing import Literal, Optional

import pytest

from rover_common.config import ConfigError, field_range, from_mapping, load_dataclass


@dataclasses.dataclass(frozen=True)
class Inner:
    gain: float = field_range(0.0, 10.0, default=1.0)


@dataclasses.dataclass(frozen=True)
class Cfg:
    name: str = "x"
    rate_hz: float = field_range(0.0, None, lo_open=True, default=10.0)
    count: int = 3
    mode: Literal["a", "b"] = "a"
    limits: tuple[float, float] = (0.0, 1.0)
    inner: Inner = Inner()
    maybe: Optional[float] = None


def test_defaults_and_values():
    c = from_mapping(Cfg, {"rate_hz": 5, "inner": {"gain": 2}, "limits": [1, 2], "maybe": 3})
    assert c.rate_hz == 5.0 and c.inner.gain == 2.0 and c.limits == (1.0, 2.0) and c.maybe == 3.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.rate_hz = 1.0  # type: ignore[misc]


@pytest.mark.parametrize("data,match", [
    ({"rate": 1}, "unknown key 'rate'"),
    ({"rate_hz": 0}, "key 'rate_hz': must be > 0"),
    ({"rate_hz": "fast"}, "key 'rate_hz': expected a number"),
    ({"count": 1.5}, "key 'count': expected an integer"),
    ({"mode": "c"}, "key 'mode': must be one of"),
    ({"limits": [1]}, "key 'limits': expected 2 items"),
    ({"inner": {"gain": 11}}, "key 'inner.gain': must be <= 10"),
    ({"inner": {"gan": 1}}, "unknown key 'inner.gan'"),
    ({"rate_hz": float("nan")}, "must be finite"),
])
def test_errors_name_the_key(data, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(Cfg, data)


def test_file_errors_name_the_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("cfg:\n  rate_hz: -1\n")
    with pytest.raises(ConfigError, match=r"c.yaml: key 'rate_hz'"):
        load_dataclass(Cfg, f, section="cfg")
    f.write_text("cfg:\n  rate_hz: [\n")
    with pytest.raises(ConfigError, match=r"c.yaml: line \d+ column \d+: invalid YAML"):
        load_dataclass(Cfg, f, section="cfg")
    with pytest.raises(ConfigError, match="missing top-level key 'other'"):
        f.write_text("cfg: {}\n")
        load_dataclass(Cfg, f, section="other")
    with pytest.raises(ConfigError, match="no such file|cannot read"):
        load_dataclass(Cfg, tmp_path / "missing.yaml")
