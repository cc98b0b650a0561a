"""Sec. 3.7 reproduction on the 4-DoF planar arm: the chapter's qualitative results.

Numbers in the comments were measured with these durations (T_s = 4 ms, 1 ms physics
step, TRUE plant / ESTIMATED controller of Table 3.1); errors are to the exact desired
dynamics, as in the thesis.
"""

from __future__ import annotations

import numpy as np
import pytest
from teleop.common.errors import ConfigError
from teleop.common.sim.mpsmc_sim import (
    SCENARIOS,
    WALL_Y,
    get_scenario,
    run_scenario,
    run_variant,
    trapezoid,
)

_cache: dict[tuple[str, float], dict] = {}


def _run(name: str, duration: float, variants=None):
    key = (name, duration, variants)
    if key not in _cache:
        _cache[key] = run_scenario(name, duration, variants)
    return _cache[key]


def test_regulation_mpsmc_vs_standard_impedance():
    r = _run("3.7.1-regulation", 5.0)
    full, imp = r["mpsmc"].metrics, r["impedance"].metrics
    # measured: full MPSMC |x - x_d| max 10.4 mm, last second 4.5 mm; impedance 905 mm
    assert full["ee_err_max"] < 0.03
    assert full["ee_err_final"] < 0.01
    assert imp["ee_err_final"] > 50 * full["ee_err_final"]
    assert imp["ee_target_final"] > 0.3  # standard impedance control visibly fails (Fig. 3.2)
    assert all(res.statuses == {"ok": 1250} for res in r.values())


def test_regulation_without_ism_has_a_reaching_phase():
    r = _run("3.7.1-regulation", 5.0)
    no_ism, full = r["mpsmc-no-ism"], r["mpsmc"]
    # measured: transient |x - x_d| max 2.59 m (vs 10.4 mm with ISM), reaching torque 3685 N m
    assert no_ism.metrics["ee_err_max"] > 20 * full.metrics["ee_err_max"]
    assert no_ism.metrics["ee_err_final"] < 0.03  # then on the manifold (measured 16 mm)
    s = no_ism.series
    early = s["t"] < 0.2
    assert np.linalg.norm(s["sigma_q"][early], axis=1).max() > 1.0  # starts far from Σ_q = 0
    assert np.linalg.norm(full.series["sigma_q"][early], axis=1).max() < 0.2  # ISM: starts on it


def test_regulation_without_null_space_sliding_keeps_an_orientation_error():
    r = _run("3.7.1-regulation", 5.0)
    nns, full = r["mpsmc-no-null-space"].metrics, r["mpsmc"].metrics
    # measured: |phi - phi_d| last second 0.153 rad vs 5.7 mrad; impedance task 5.0 mm max
    assert nns["phi_err_final"] > 10 * full["phi_err_final"]
    assert nns["ee_err_max"] < 0.01  # the impedance task itself is still executed


def test_saturation_holds_only_with_the_sliding_share():
    r = _run("3.7.3-saturation", 3.0)
    # measured: max |tau| 500.000 N m with the share of (3.68), 1917 N m without
    assert r["share"].metrics["tau_req_max"] <= 500.0 + 1e-3
    assert r["no-share"].metrics["tau_req_max"] > 1.5 * 500.0
    # the price: an error to the unsaturated desired dynamics (measured 0.10 m max)
    assert 0.01 < r["share"].metrics["ee_err_max"] < 0.3


def test_joint_limits_hold_only_with_adaptation():
    """Fig. 3.11 with reachable limits: they bind on the way (q1 <= 2.75, q2 <= -1.2,
    q3 <= -1.5 against an unconstrained peak of q1 = 2.855, q3 = -1.391 and an end at
    q2 = -0.938) and the end-effector target is reached inside them."""
    r = _run("3.7.3-joint-limits", 6.0)
    ad, no = r["adaptation"], r["no-adaptation"]
    upper = np.array([2.75, -1.2, -1.5])
    # measured: worst violation 0.1 mrad with adaptation, 332 mrad without
    assert ad.metrics["joint_limit_violation"] < 0.005
    assert no.metrics["joint_limit_violation"] > 0.05
    # the limits bind: q1, q2, q3 reach their bounds with adaptation
    assert np.all(ad.series["q"][:, :3].max(axis=0) > upper - 2e-3)
    # ... with a small impedance error: the target is reached (measured 1.2 mm at 8 s),
    # the impedance equation's late peak-to-peak stays small (3.0 N; 10.3 N without)
    assert ad.metrics["ee_target_final"] < 0.02
    assert ad.metrics["impedance_err_p2p_late"] < 0.5 * no.metrics["impedance_err_p2p_late"]
    # without adaptation the motion is erratic: the last link spins (q4 up to 8.4 rad)
    assert no.metrics["ee_err_max"] > 1.0 > ad.metrics["ee_err_max"]


def test_orientation_is_unwrapped():
    """A link that turns past +-pi is followed continuously (no 2 pi jumps in the
    series, the figures or the errors)."""
    no = _run("3.7.3-joint-limits", 6.0)["no-adaptation"].series
    assert np.abs(np.diff(no["q"][:, 3])).max() < 0.5  # the joints move continuously ...
    phi = no["phi"]
    assert np.abs(np.diff(phi)).max() < 0.5  # ... and so does the orientation
    assert np.ptp(phi) > 0.0


def test_delay_contact_prediction_keeps_the_contact_impedance():
    """Fig. 3.13: against the wall with a two-step actuation delay, prediction keeps the
    desired impedance in contact, at the price of a slightly larger position error."""
    r = _run("3.7.4-delay-contact", 5.0)
    d, p, free = (r[k].metrics for k in ("delay", "delay-prediction", "no-delay"))
    for m in (d, p, free):
        assert m["forbidden_violation"] < 1e-3
        assert m["force_max"] > 1.0  # the contact is established
    # measured (5 s): RMS impedance error 5.12 N (delay), 0.92 N (prediction), 0.80 N (no
    # delay); peak-to-peak over the second half 29.6 / 8.0 / 7.6 N (at 10 s: 30.6 / 1.0 /
    # 5.1 N); position error max 14.5 / 15.6 / 12.1 mm
    assert p["impedance_err_rms"] < 0.3 * d["impedance_err_rms"]
    assert p["impedance_err_p2p_late"] < 0.5 * d["impedance_err_p2p_late"]
    assert p["ee_err_max"] < 0.03
    assert p["ee_err_max"] > free["ee_err_max"]  # "some performance deterioration"
    assert abs(r["delay-prediction"].series["force"][-1, 1]) == pytest.approx(1.538, abs=0.1)


def test_delay_prediction_shrinks_the_limit_cycle():
    r = _run("3.7.4-delay", 6.0)
    d, p, free = (r[k].metrics for k in ("delay", "delay-prediction", "no-delay"))
    # measured: RMS impedance error 5.79 N (delay) -> 0.59 N (prediction); 0.57 N without delay
    assert p["impedance_err_rms"] < 0.3 * d["impedance_err_rms"]
    assert p["impedance_err_rms"] < 2 * free["impedance_err_rms"]
    # measured: RMS |Σ_q| 0.059 -> 0.020 rad/s
    assert p["sigma_rms"] < 0.5 * d["sigma_rms"]
    assert p["ee_err_max"] < 0.02  # tracking still accurate (measured 9.5 mm)


def test_contact_with_the_wall_and_the_forbidden_region():
    res = _run("3.7.2-contact", 5.0, ("regulation",))["regulation"]
    m, s = res.metrics, res.series
    # measured: |x - x_d| max 12.1 mm (the desired dynamics see the measured contact force),
    # forbidden-box violation 0, peak force 6.3 N at impact
    assert m["ee_err_max"] < 0.03
    assert m["forbidden_violation"] < 1e-3
    # steady contact: K (3 - y) = K_e (y - y_wall) -> F = 4 * 100 * 0.4 / 104 = 1.54 N
    assert abs(s["force"][-1, 1]) == pytest.approx(1.538, abs=0.05)
    assert s["x"][-1, 1] == pytest.approx(WALL_Y + 1.538 / 100, abs=2e-3)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_is_deterministic(name):
    sc = get_scenario(name)
    for v in sc.variants:
        a = run_variant(sc, v, 0.12)
        b = run_variant(sc, v, 0.12)
        for key in ("q", "tau", "x_des", "sigma_q"):
            np.testing.assert_array_equal(a.series[key], b.series[key])
        assert np.all(np.isfinite(a.series["tau"]))


def test_registry_and_reference():
    with pytest.raises(ConfigError, match="known") as exc:
        get_scenario("3.7.9-flying")
    assert "3.7.1-regulation" in str(exc.value)
    ref = trapezoid(np.array([0.897, -0.518]), np.array([2.0, 3.0]))
    _x, xd, _xdd = ref(ref.duration / 2)
    assert np.linalg.norm(xd) == pytest.approx(0.6)  # cruise at v_max
    assert np.linalg.norm(ref(1.0)[2]) == pytest.approx(0.3)  # a_max
    np.testing.assert_allclose(ref(ref.duration + 1)[0], [2.0, 3.0])
