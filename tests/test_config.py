"""Scenario loading: defaults, overrides, and one clear error naming each bad key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from teleop.common.errors import ConfigError
from teleop.common.runtime.scenario import load_scenario, scenario_from_dict
from teleop.common.scenario.config import parse_override


def test_defaults_are_the_thesis_sec_4_6_scenario() -> None:
    sc = load_scenario()
    imp = sc.impedance
    assert (imp.Mm, imp.Dm, imp.Km, imp.Ms, imp.Ds, imp.Ks, imp.kp, imp.kf) == (0.2, 20, 0, 0.2, 6, 40, 1, 1)
    assert sc.scheme == {"name": "llewellyn", "tau": 0.0189}
    assert sc.master.rate == 1000 and sc.slave.rate == 250
    assert sc.slave.environment.position == 0.1
    d = sc.channel.master_to_slave.delay
    assert (d["kind"], d["d_min"], d["d_max"]) == ("variable", 0.02, 0.2)
    assert sc.master.substeps == 10 and sc.slave.substeps == 80


def test_file_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text('[scenario]\nname = "x"\nduration = 2.0\n[slave.environment]\nstiffness = 600.0\n')
    sc = load_scenario(f, ["slave.environment.damping=7", 'scheme={name="none"}'])
    assert sc.scenario.name == "x" and sc.scenario.duration == 2.0
    assert sc.slave.environment.stiffness == 600.0 and sc.slave.environment.damping == 7
    assert sc.slave.rate == 250  # station defaults survive a partial table
    assert sc.scheme_name == "none"
    assert "stiffness = 600.0" in sc.source and "damping=7" in sc.source


@pytest.mark.parametrize(
    ("data", "key", "words"),
    [
        ({"scenario": {"durration": 1.0}}, "scenario.durration", "unknown key"),
        ({"bogus": {}}, "bogus", "unknown key"),
        ({"scenario": {"duration": "ten"}}, "scenario.duration", "must be a number"),
        ({"scenario": {"duration": True}}, "scenario.duration", "must be a number"),
        ({"scenario": {"duration": -1.0}}, "scenario.duration", "must be >"),
        ({"scenario": {"dof": 4}}, "scenario.dof", "must be in"),
        ({"scenario": {"clock": "fast"}}, "scenario.clock", "unknown value"),
        ({"impedance": {"Mm": 0.0}}, "impedance.Mm", "must be >"),
        ({"master": {"rate": 1000, "substep": 3e-4}}, "master.substep", "does not divide"),
        ({"slave": {"rate": 300}}, "slave.rate", "microseconds"),
        ({"slave": {"environment": {"axis": 2}}}, "slave.environment.axis", "dof"),
        ({"scheme": {"name": "magic"}}, "scheme.name", "known: llewellyn, none"),
        ({"scheme": {"name": "llewellyn", "tau": 0.01, "gain": 2}}, "scheme.gain", "unknown key"),
        ({"channel": {"master_to_slave": {"delay": {"kind": "warp"}}}},
         "channel.master_to_slave.delay.kind", "unknown delay model"),
        ({"channel": {"slave_to_master": {"loss": {"kind": "bernoulli", "p": 1.5}}}},
         "channel.slave_to_master.loss.p", "must be <"),
        ({"channel": {"master_to_slave": {"delay": {"kind": "trace", "path": "missing.csv"}}}},
         "channel.master_to_slave.delay.path", "missing.csv"),
        ({"master": {"operator": {"script": "waypoints", "waypoints": [[0.0, 0.0], [0.0, 1.0]]}}},
         "master.operator.waypoints[1]", "increase"),
        ({"master": {"operator": {"script": "waypoints", "waypoints": [[0.0, 0.0, 1.0]]}}},
         "master.operator.waypoints[0]", "1 + dof"),
        ({"transport": {"master_listen": "tcp/1.2.3.4:1"}}, "transport.master_listen", "array"),
    ],
)
def test_bad_values_name_the_key(data: dict, key: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    assert info.value.key == key, str(info.value)
    assert words in str(info.value)


def test_unsafe_llewellyn_tuning_is_refused_unless_allowed() -> None:
    # Sec. 4.6 tuning without the filter fails the Llewellyn check (Lambda < 0).
    with pytest.raises(ConfigError) as info:
        load_scenario(None, ["scheme.tau=0.0"])
    assert info.value.key == "scheme" and "allow_unstable" in str(info.value)
    sc = load_scenario(None, ["scheme.tau=0.0", "scenario.allow_unstable=true"])
    assert sc.scheme["tau"] == 0.0


def test_tau_auto_is_the_critical_constant() -> None:
    from teleop.channel.schemes import make_scheme

    sc = load_scenario(None, ['scheme.tau="auto"'])
    # (4.30): tau_c = Ms sqrt(kp kf / (Dm Ds)) = 0.2 / sqrt(120)
    assert make_scheme(sc).tau == pytest.approx(0.2 / 120 ** 0.5)


def test_missing_file_and_syntax_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\n")
    with pytest.raises(ConfigError, match="TOML syntax"):
        load_scenario(bad)


def test_override_parsing() -> None:
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override('a="x"') == (["a"], "x")
    assert parse_override("a=bare") == (["a"], "bare")
    with pytest.raises(ConfigError):
        parse_override("no-equals")


def test_deploy_scenarios_load() -> None:
    root = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"
    files = sorted(root.glob("*.toml"))
    assert files, "deploy/scenarios has example scenarios"
    for f in files:
        if "assist" in tomllib.loads(f.read_text()):  # the hands-on experiment of Sec. 6.4
            from teleop.common.stations.hands_on_experiment import load_assist_scenario

            load_assist_scenario(f)
        else:
            load_scenario(f)
