"""Assistance of Sec. 6.3 (6.9)-(6.13) on the simulated hands-on station."""

from __future__ import annotations

import time

import numpy as np
import pytest

from teleop.common.errors import ConfigError
from teleop.common.intent.assist import Admittance, Assistance, arbitration, smoothed_max
from teleop.common.stations.hands_on_experiment import assistance_summary, load_assist_scenario
from teleop.common.intent.models_stub import FixedEstimate
from teleop.common.intent.assist import WorkspaceMap
from teleop.common.intent.worker import InferenceWorker
from teleop.common.stations.hands_on import AssistedLoop, HandsOnArm


def test_arbitration_is_one_minus_normalised_entropy() -> None:
    assert arbitration(np.full(4, 0.25)) == pytest.approx(0.0, abs=1e-12)
    assert arbitration(np.array([0.0, 1.0, 0.0, 0.0])) == pytest.approx(1.0)
    p = np.array([0.1, 0.6, 0.2, 0.1])
    assert arbitration(p) == pytest.approx(1 + np.sum(p * np.log(p)) / np.log(4))


def test_logistic_smoothing_of_the_maximum() -> None:
    assert smoothed_max(0.2, 0.0, 3.0) == 0.0
    eps = 1e-6
    assert smoothed_max(0.2, eps, 3.0) / eps == pytest.approx(3.0, rel=1e-4)  # slope k at the goal
    assert smoothed_max(0.2, 10.0, 3.0) == pytest.approx(0.2)  # saturates at x'_max
    v, d, k = 0.15, 0.04, 2.0
    assert smoothed_max(v, d, k) == pytest.approx(2 * v / (1 + np.exp(-2 * k * d / v)) - v)


GOALS = np.array([[0.5, 0.0, 0.5], [0.3, 0.3, 0.4], [0.6, -0.2, 0.6]])
SURE_G1 = np.array([0.01, 0.97, 0.01, 0.01])


def test_pulling_away_makes_the_assistance_vanish() -> None:
    a = Assistance(GOALS, threshold=0.6, slope=3.0)
    x = np.array([0.2, 0.0, 0.5])
    n = np.array([1.0, 0.0, 0.0])
    st = a.step(x, 0.1 * n, 5.0 * n, SURE_G1, None)
    assert st.mode == "goal" and st.vmax == pytest.approx(0.1) and st.velocity @ n > 0
    st = a.step(x, 0.05 * n, np.zeros(3), SURE_G1, None)  # F_h = 0: keeps its maximum (6.10)
    assert st.vmax == pytest.approx(0.1)
    st = a.step(x, 0.04 * n, -1.0 * n, SURE_G1, None)  # pulled away: x'_max = max(0, x'_h . n)
    assert st.vmax == pytest.approx(0.04)
    st = a.step(x, -0.01 * n, -3.0 * n, SURE_G1, None)
    assert st.vmax == 0.0 and np.all(st.velocity == 0.0)


def test_goal_change_resets_and_g0_uses_the_prediction() -> None:
    a = Assistance(GOALS)
    x = np.array([0.2, 0.0, 0.5])
    a.step(x, np.array([0.1, 0, 0]), np.array([5.0, 0, 0]), SURE_G1, None)
    st = a.step(x, np.zeros(3), np.zeros(3), np.array([0.9, 0.05, 0.03, 0.02]), x + np.array([0.0, 0.02, 0.0]))
    assert st.mode == "prediction" and st.vmax == 0.0  # reset, and (6.12) with F_h = 0 gives nothing
    # Below the threshold a predefined goal also falls back to the prediction.
    st = a.step(x, np.array([0, 0.1, 0]), np.array([0, 2.0, 0]), np.array([0.3, 0.4, 0.2, 0.1]), x + np.array([0, 0.02, 0]))
    assert st.mode == "prediction" and st.velocity[1] > 0


def _station(force_law, probs, assisted=True, latency=1):
    arm = HandsOnArm(0.004, force_law, seed=0)
    goal = arm.p0 + np.array([0.15, 0.1, -0.05])
    goals = np.stack([goal, arm.p0 + [0.0, -0.2, 0.0], arm.p0 + [0.1, 0.2, 0.1]])
    worker = InferenceWorker(FixedEstimate(probs), lockstep=True, latency=latency)
    loop = AssistedLoop(arm, _NoHuman(), Admittance(10.0, 50.0, 0.004), Assistance(goals, 0.6, 3.0) if assisted else None,
                        worker, WorkspaceMap(np.zeros(3), 1.0))
    return arm, goal, loop, worker


class _NoHuman:
    label = 0

    def update(self, t: float) -> None:
        pass


def test_confident_goal_is_reached_with_the_hands_off() -> None:
    box: list = []

    def law(t, x, v):
        # A short push towards the goal, then the user lets go (F_h = 0).
        return 20.0 * box[0] / np.linalg.norm(box[0]) if t < 0.15 else np.zeros(3)

    arm, goal, loop, worker = _station(law, SURE_G1)
    box.append(goal - arm.p0)
    try:
        for _ in range(int(6.0 / 0.004)):
            loop.step()
    finally:
        worker.close()
    x, xd = arm.tcp()
    assert np.linalg.norm(x - goal) < 0.01 and np.linalg.norm(xd) < 0.02
    # Without the assistance the same push stops far short.
    arm2, goal2, loop2, w2 = _station(law, SURE_G1, assisted=False)
    try:
        for _ in range(int(6.0 / 0.004)):
            loop2.step()
    finally:
        w2.close()
    assert np.linalg.norm(arm2.tcp()[0] - goal2) > 0.1


def test_assistance_decays_when_g0_is_most_probable() -> None:
    box: list = []

    def law(t, x, v):
        return 20.0 * box[0] / np.linalg.norm(box[0]) if t < 0.4 else np.zeros(3)

    class Ahead(FixedEstimate):
        def step(self, pos, vel):  # the prediction: 200 ms ahead along the current velocity
            e = super().step(pos, vel)
            e.predicted_position = np.asarray(pos) + 0.2 * np.asarray(vel)
            return e

    arm, goal, loop, worker = _station(law, np.array([0.9, 0.04, 0.03, 0.03]))
    worker.estimator = Ahead(np.array([0.9, 0.04, 0.03, 0.03]))
    box.append(goal - arm.p0)
    speeds = []
    try:
        for _ in range(int(3.0 / 0.004)):
            loop.step()
            speeds.append(np.linalg.norm(arm.tcp()[1]))
    finally:
        worker.close()
    L = loop.log.arrays()
    assert max(speeds) > 0.1
    assert speeds[-1] < 0.005 and np.linalg.norm(L["xd_a"][-1]) < 1e-3
    assert set(L["goal"][L["alpha"] > 0]) <= {0}


def test_worker_lockstep_and_never_blocking() -> None:
    class Slow(FixedEstimate):
        def step(self, pos, vel):
            time.sleep(0.05)
            return super().step(pos, vel)

    w = InferenceWorker(Slow(SURE_G1), lockstep=False)
    w.submit(0, np.zeros(3), np.zeros(3))
    t0 = time.perf_counter()
    assert w.poll(1) is None  # not ready yet: the loop does not wait
    assert time.perf_counter() - t0 < 0.02
    time.sleep(0.2)
    assert w.poll(2) is not None
    w.close()
    w = InferenceWorker(Slow(SURE_G1), lockstep=True, latency=3)
    w.submit(0, np.zeros(3), np.zeros(3))
    assert w.poll(2) is None and w.poll(3) is not None  # exactly `latency` ticks after its sample
    w.close()


def test_scenario_and_summary() -> None:
    a, e = load_assist_scenario(None)
    assert a.mass == 10.0 and a.damping == 50.0 and a.period == 0.004 and e.subjects >= 14
    with pytest.raises(ConfigError, match="assist.bogus"):
        load_assist_scenario(None, ["assist.bogus=1"])
    with pytest.raises(ConfigError, match="experiment.sequence"):
        load_assist_scenario(None, ["experiment.sequence=['G7']"])
    with pytest.raises(ConfigError, match="assist.network_rate"):
        load_assist_scenario(None, ["assist.network_rate=7.0"])
    s = assistance_summary(np.array([10.0, 12, 9, 11, 10, 13, 8]), np.array([9.0, 10, 8.5, 9, 9, 11, 7.5]))
    assert s["ci95"][0] < s["mean_reduction_percent"] < s["ci95"][1] and 0 < s["wilcoxon_p"] < 0.05


def test_admittance_station_tracks_f_over_d_and_keeps_orientation() -> None:
    """A steady 10 N push gives x' -> F / D = 0.2 m/s (6.7) on the simulated Panda."""
    arm = HandsOnArm(0.004, lambda t, x, v: np.array([0.0, 10.0, 0.0]), seed=0)
    adm = Admittance(10.0, 50.0, 0.004)
    R0 = arm.robot.compute(arm.plant.q, arm.plant.v).pose("panda_hand_tcp")[0].copy()
    for _ in range(int(1.5 / 0.004)):
        xdd, xd = adm.step(arm.wrist_force())
        arm.step(xdd, xd)
    _, v = arm.tcp()
    np.testing.assert_allclose(v, [0.0, 0.2, 0.0], atol=0.01)
    R = arm.robot.compute(arm.plant.q, arm.plant.v).pose("panda_hand_tcp")[0]
    import pinocchio as pin

    assert np.linalg.norm(pin.log3(R @ R0.T)) < np.radians(2.0)  # orientation held within 2 deg


def test_process_worker_never_blocks_and_answers() -> None:
    import functools

    from teleop.common.intent.worker import ProcessInferenceWorker

    w = ProcessInferenceWorker(functools.partial(FixedEstimate, SURE_G1), lockstep=False)
    try:
        w.submit(0, np.ones(3), np.zeros(3))
        t0 = time.perf_counter()
        w.poll(1)
        assert time.perf_counter() - t0 < 0.05  # polling does not wait for the child
        deadline = time.perf_counter() + 30.0
        while w.poll(2) is None and time.perf_counter() < deadline:
            time.sleep(0.05)
        est = w.poll(3)
        np.testing.assert_allclose(est.probabilities, SURE_G1)
        np.testing.assert_allclose(est.predicted_position, np.ones(3))
    finally:
        w.close()
    lock = ProcessInferenceWorker(functools.partial(FixedEstimate, SURE_G1), lockstep=True, latency=2)
    try:
        lock.submit(0, np.zeros(3), np.zeros(3))
        assert lock.poll(1) is None and lock.poll(2) is not None
    finally:
        lock.close()
