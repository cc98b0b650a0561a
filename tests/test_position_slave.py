"""The position-controlled slave of chapter 2 on the Sec. 2.5.1 wall scenario, in lockstep."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from teleop.common.runtime.scenario import load_scenario
from teleop.common.errors import ConfigError
from teleop.runner import run_inprocess
from teleop.slave.position import PositionSlave
from teleop.summary import fixture_summary

WALL = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec2_5_1_wall.toml"
X_WALL = 0.40


@pytest.fixture(scope="module")
def wall_logs(tmp_path_factory):
    return tmp_path_factory.mktemp("wall")


@pytest.fixture(scope="module")
def wall_run(wall_logs):
    sc = load_scenario(WALL, ["scenario.clock=lockstep"])
    run = run_inprocess(sc, log_dir=wall_logs)
    slave = run.slave.recorder
    return sc, run, {k: slave.columns(k) for k in slave._rows}, run.master.recorder.columns("/master/state")


def test_logs_summary_and_plot(wall_run, wall_logs) -> None:
    """The MCAP logs read back give the same summary; ``teleop plot`` adds Figs. 2.4-2.6."""
    from teleop.common.runtime.mcaplog import read_arrays
    from teleop.plot import _plot

    from _support import validate_log

    _, _, s, _ = wall_run
    counts = validate_log(wall_logs / "slave.mcap")  # every record against its JSON schema
    assert counts["/fixture/wall"] == counts["/position"] == counts["/slave/state"] == 9 * 250
    logged = read_arrays(wall_logs / "slave.mcap")
    assert {"/position", "/fixture/wall", "/fixture/joints"} <= set(logged)
    assert fixture_summary(logged, 1 / 250) == fixture_summary(s, 1 / 250)
    written = _plot([wall_logs / "master.mcap", wall_logs / "slave.mcap"], wall_logs / "plot.png")
    assert [p.name for p in written] == ["plot.png", "plot_fixtures.png"]
    assert all(p.stat().st_size > 10_000 for p in written)


def test_hard_wall_is_never_violated(wall_run) -> None:
    sc, run, s, _ = wall_run
    x = s["/position"]["x"][:, 0]  # the measured TCP of the MuJoCo arm
    assert x.size == 9 * 250
    assert np.all(x - X_WALL < 1e-4), (x - X_WALL).max()
    wall = s["/fixture/wall"]
    assert wall["violation"].max() < 1e-4
    assert wall["active"].any()
    assert set(s["/position"]["status"]) == {"ok"}
    assert s["/position"]["tracking"].max() < 1e-3  # the tight joint loop: an integrator chain


def test_slave_decelerates_before_the_wall(wall_run) -> None:
    _, _, s, _ = wall_run
    x = s["/position"]["x"][:, 0]
    v = np.gradient(x, 1.0 / 250)
    h = X_WALL - x
    touch = int(np.argmax(h < 5e-4))  # first within 0.5 mm of the wall
    first = int(np.argmax(s["/fixture/wall"]["active"]))
    approach = v[:touch]
    assert approach.max() > 0.1  # it came at more than 10 cm/s ...
    assert first < touch and v[touch] < 0.2 * approach.max()  # ... and was braking by the wall's row before
    # the barrier's invariant (barrier.py): the approach speed never exceeds λ h
    assert np.all(v - 20.0 * h < 2e-3)


def test_feedback_only_in_contact(wall_run) -> None:
    _, _, s, m = wall_run
    F = np.linalg.norm(s["/slave/state"]["F_e"], axis=1)
    active = s["/fixture/wall"]["active"] | s["/fixture/joints"]["active"]
    assert np.all(F[~active] == 0.0)
    assert np.all(F[active] > 0.0)
    # rendered at the master through the channel: -k_f F_e^d opposes the push (+x)
    Ffb = m["F_fb"][:, 0]
    assert Ffb.max() > 5.0 and Ffb.min() >= 0.0
    summ = fixture_summary(s, 1 / 250)
    assert summ["feedback"]["free_motion_max_N"] == 0.0 and summ["feedback"]["contact_mean_N"] > 5.0
    assert summ["fixtures"]["wall"]["kind"] == "hard" and summ["fixtures"]["wall"]["unit"] == "m"
    assert summ["fixtures"]["wall"]["max_violation"] < 1e-4 and summ["fixtures"]["wall"]["active_s"] > 3.0


def test_felt_stiffness_is_the_controller_gain(wall_run) -> None:
    """(2.25a): in contact the operator feels Z_m + C, i.e. a stiffness k_p k_f K_s (K_s = 2 Q K_P).

    Two holds at different depths: ΔF_fb / Δx_m = k_p k_f K_s within 3 %.
    """
    sc, _, _, m = wall_run
    t, x, F = m["t"], m["x_m"][:, 0], m["F_fb"][:, 0]
    a = (t > 3.8) & (t < 4.5)
    b = (t > 6.3) & (t < 7.0)
    k = (F[b].mean() - F[a].mean()) / (x[b].mean() - x[a].mean())
    imp = sc.impedance
    expected = imp.kp * imp.kf * imp.Ks
    assert abs(k - expected) < 0.03 * expected, (k, expected)


def test_position_slave_config_errors() -> None:
    with pytest.raises(ConfigError) as exc:
        PositionSlave(load_scenario(WALL, ["scenario.dof=1", "master.operator.script=press"]))
    assert exc.value.key == "scenario.dof"
    with pytest.raises(ConfigError) as exc:
        PositionSlave(load_scenario(WALL, ["slave.options.speed=2"]))
    assert exc.value.key == "slave.options.speed"
    with pytest.raises(ConfigError) as exc:
        PositionSlave(load_scenario(WALL, ['slave.options.solver="nope"']))
    assert exc.value.key == "slave.options.solver"
    with pytest.raises(ConfigError) as exc:
        PositionSlave(load_scenario(WALL, ['slave.fixtures=[{name="w", kind="halfspace", frame="nope", axis="x", min=0}]']))
    assert exc.value.key == "slave.fixtures" and "nope" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        PositionSlave(load_scenario(WALL, ['slave.fixtures=[{name="fov", kind="image_band", lower=[0, 0], upper=[1, 1]}]']))
    assert exc.value.key == "slave.fixtures[0].kind"  # a band needs a camera


def test_bubble_moves_the_slave_beyond_the_scaled_workspace() -> None:
    """Sec. 2.5.2: the master held outside its bubble drives the slave at a rate."""
    from teleop.channel.schemes.base import SlaveReference

    sc = load_scenario(WALL, ["slave.options.bubble=[0.02, inf, inf]", "slave.options.bubble_rate=2.0"])
    st = PositionSlave(sc)
    z = np.zeros(3)
    x_m = np.array([-0.03, 0.0, 0.0])  # 1 cm outside the bubble, away from the wall
    for k in range(250):
        st.step(k * 0.004, 0.004, SlaveReference(x_m, z, z, z), 0.0)
    # after 1 s: origin drifted by k_v (|x_m| - r) t = 2 * 0.01 * 1 = 0.02 m beyond k_p r = 0.04 m
    # (the origin advances after each mapping: 249 periods of drift by the last one)
    np.testing.assert_allclose(st.x_des - st.p0, [-0.04 - 2.0 * 0.01 * 249 * 0.004, 0.0, 0.0], atol=1e-9)
    assert st.view().x[0] < -0.05  # and the slave follows
