"""Scenario validation without gaps (issue 10, item 5): each class of malformed file
that once crashed, hung or failed late exits 2 with one message naming the key or the
file; random TOML tables never raise anything but ConfigError."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teleop.cli import main as teleop_main
from teleop.channel.checks import check_channel
from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import load_scenario, scenario_from_dict
from teleop.common.scenario.config import parse_scenario, read_scenario

DEEP = "[" * 3000 + "]" * 3000

#: (class, scenario text, key named in the message); the file name is named as "FILE"
CASES = [
    ("huge duration", "[scenario]\nduration = 1e300\n", "scenario.duration"),
    ("tiny duration", "[scenario]\nduration = 1e-300\n", "scenario.duration"),
    ("binary garbage", None, "FILE"),
    ("3000-deep nested array", f"[master.operator]\nwaypoints = {DEEP}\n", "FILE"),
    ("negative seed", "[scenario]\nseed = -1\n", "scenario.seed"),
    ("huge watchdog timeout", "[watchdog]\ntimeout_periods = 1e308\n", "watchdog.timeout_periods"),
    ("huge fade time", "[watchdog]\nfade_time = 1e300\n", "watchdog.fade_time"),
    ("tiny substep (hung)", "[master]\nsubstep = 1e-300\n", "master.substep"),
    ("operator depth 1e300 (failed late)", "[master.operator]\ndepth = 1e300\n", "master.operator.depth"),
    ("wall position 1e300 (failed late)", "[slave.environment]\nposition = 1e300\n", "slave.environment.position"),
    ("options of the ideal station", "[master.options]\njunk = 1\n", "master.options.junk"),
]


def _write(tmp_path: Path, name: str, text: str | None) -> Path:
    path = tmp_path / f"{name.split()[0]}.toml"
    if text is None:
        path.write_bytes(bytes(range(256)) * 8 + b"\xff\xfe\x00garbage")
    else:
        path.write_text(text)
    return path


@pytest.mark.parametrize(("name", "text", "key"), CASES, ids=[c[0] for c in CASES])
def test_each_malformed_class_exits_2_naming_the_key(name: str, text: str | None, key: str,
                                                     tmp_path: Path, capsys) -> None:
    path = _write(tmp_path, name, text)
    rc = teleop_main(["master", "-s", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    named = str(path) if key == "FILE" else key
    assert f"error: {named}:" in lines[0], lines[0]
    assert not (tmp_path / "out" / "master.mcap").exists(), "nothing starts on a bad scenario"


def test_binary_garbage_through_the_real_command(tmp_path: Path) -> None:
    path = _write(tmp_path, "garbage", None)
    p = subprocess.run([sys.executable, "-m", "teleop", "slave", "-s", str(path), "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and str(path) in p.stderr and "UTF-8" in p.stderr


def test_deep_nesting_in_an_override_is_refused() -> None:
    with pytest.raises(ConfigError) as exc:
        load_scenario(None, [f"master.operator.waypoints={DEEP}"])
    assert exc.value.key == "master.operator.waypoints"


def test_bounds_hold_at_both_ends_and_defaults_load() -> None:
    load_scenario(None, [])  # the defaults are inside every bound
    for key, bad in [("impedance.Mm", "1e9"), ("impedance.Mm", "1e-12"), ("limits.force", "1e30"),
                     ("transport.startup_timeout", "1e12"), ("log.flush_interval", "1e-9"),
                     ("master.operator.waypoints", "[[0.0, 1e300]]"), ("scenario.seed", str(2**64))]:
        with pytest.raises(ConfigError) as exc:
            load_scenario(None, [f"{key}={bad}"])
        assert exc.value.key.startswith(key), (key, exc.value)


# ---------------------------------------------------------------------------- property

_KEYS = {
    "scenario": ["name", "duration", "seed", "clock", "dof", "allow_unstable"],
    "impedance": ["Mm", "Dm", "Km", "Ms", "Ds", "Ks", "kp", "kf"],
    "master": ["kind", "rate", "substep", "options", "operator"],
    "slave": ["kind", "rate", "substep", "options", "environment"],
    "watchdog": ["timeout_periods", "hold_damping", "fade_time", "resume_time"],
    "limits": ["position", "velocity", "force"],
    "transport": ["key_prefix", "mode", "master_listen", "slave_connect", "tls", "startup_timeout"],
    "log": ["chunk_size", "flush_interval"],
    "channel": ["master_to_slave", "slave_to_master"],
    "scheme": ["name", "tau", "junk"],
}

_scalars = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=8),
    st.sampled_from(["ideal", "arm", "press", "wall", "lockstep", "realtime", "tdp", "none",
                     "llewellyn", "variable", "gilbert_elliott", "tcp/0.0.0.0:1", "tls/x:1"]),
)
_values = st.recursive(_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4),
    st.dictionaries(st.sampled_from(["kind", "d_min", "d_max", "p", "x", "ca", "delay", "loss",
                                     "operator", "depth", "waypoints"]), inner, max_size=4)),
    max_leaves=12)


@st.composite
def _tables(draw) -> dict:
    out: dict = {}
    for table in draw(st.lists(st.sampled_from(sorted(_KEYS)), max_size=4, unique=True)):
        keys = draw(st.lists(st.sampled_from(_KEYS[table]), max_size=3, unique=True))
        out[table] = {k: draw(_values) for k in keys}
    if draw(st.booleans()):
        out[draw(st.text(max_size=5))] = draw(_values)
    return out


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_tables())
def test_random_tables_raise_only_config_error(data: dict) -> None:
    # The layers themselves, not load_scenario's catch-all backstop (tested below).
    try:
        check_channel(parse_scenario(data))
    except ConfigError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_as_a_file_raise_only_config_error(tmp_path_factory, raw: bytes) -> None:
    path = tmp_path_factory.mktemp("raw") / "s.toml"
    path.write_bytes(raw)
    try:
        check_channel(read_scenario(path, []))
    except ConfigError:
        pass


def test_any_exception_while_loading_becomes_one_config_error(monkeypatch) -> None:
    import teleop.common.runtime.scenario as rs

    def broken(sc):
        raise ZeroDivisionError("a model's check with a bug")

    monkeypatch.setattr(rs, "check_channel", broken)
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict({})
    assert exc.value.key == "scenario" and "ZeroDivisionError" in str(exc.value)


def test_tomllib_really_fails_on_the_deep_file() -> None:
    """The 3000-deep case exercises the recursion path (not only the depth check)."""
    with pytest.raises(RecursionError):
        tomllib.loads(f"x = {DEEP}")
