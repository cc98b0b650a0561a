"""1 to 3 Cartesian DoF: vectors of length dof everywhere, the wall on its own axis."""

from __future__ import annotations

import numpy as np
from _support import make_scenario
from teleop.common.analysis.metrics import run_metrics
from teleop.runner import run_inprocess


def test_three_dof_free_motion_tracks_every_axis() -> None:
    sc = make_scenario("scenario.dof=3", 'master.operator.script="free"', "scenario.duration=4",
                       'slave.environment.kind="none"')
    r = run_inprocess(sc)
    m, s = r.master.recorder.columns("/master/state"), r.slave.recorder.columns("/slave/state")
    assert s["x_s"].shape == (1000, 3) and m["x_m"].shape == (4000, 3)
    assert (np.ptp(s["x_s"], axis=0) > 0.05).all(), "every axis moved"
    met = run_metrics(sc, m, s)
    assert met["free_motion_tracking_rms"] < 5e-3  # slave vs its delayed reference [m]
    assert met["max_contact_force"] == 0.0


def test_wall_acts_on_its_axis_only() -> None:
    sc = make_scenario("scenario.dof=2", "slave.environment.axis=1", "slave.environment.stiffness=600",
                       "scenario.duration=5")
    r = run_inprocess(sc)
    s = r.slave.recorder.columns("/slave/state")
    assert np.abs(s["F_e"][:, 0]).max() == 0.0
    assert s["F_e"][:, 1].max() > 1.0
    assert np.abs(s["x_s"][:, 0]).max() < 1e-9  # the operator only pushes along the wall normal
