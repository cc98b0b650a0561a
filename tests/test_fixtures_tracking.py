"""The Sec. 2.5.2 object-tracking scenario (Table 2.1/2.2) in lockstep, on a shortened script."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from teleop.common.runtime.scenario import load_scenario
from teleop.runner import run_inprocess

TRACKING = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "sec2_5_2_tracking.toml"
# the file's script at its speeds, with shorter rests: sideways until the band holds the
# object (t < 5.3 s), then back into the wall while the elbow meets the bar
WAYPOINTS = ("[[0,0,0,0],[0.3,0,0,0],[2.8,0,0.09,0],[3.8,0,0.09,0],[5.3,0,0,0],[5.6,0,0,0],"
             "[8.3,-0.085,0,0.02],[9.3,-0.085,0,0.02]]")


@pytest.fixture(scope="module")
def tracking():
    sc = load_scenario(TRACKING, ["scenario.clock=lockstep", "scenario.duration=9.3",
                                  f"master.operator.waypoints={WAYPOINTS}"])
    run = run_inprocess(sc)
    rec = run.slave.recorder
    return sc, {k: rec.columns(k) for k in rec._rows}


def test_no_hard_fixture_is_ever_violated(tracking) -> None:
    sc, s = tracking
    assert s["/fixture/elbow_bar"]["value"][:, 0].min() >= 0.20 - 1e-6   # elbow beyond the bar
    assert s["/position"]["x"][:, 0].min() >= 0.55 - 1e-6                # TCP off the wall
    assert s["/position"]["x"][:, 2].min() >= 0.10 - 1e-6                # and off the table
    p = s["/fixture/fov"]["value"].reshape(-1, 4, 2)                     # true features, 4 corners
    assert p[..., 0].min() >= 32.0 and p[..., 0].max() <= 608.0
    assert p[..., 1].min() >= 24.0 and p[..., 1].max() <= 384.0
    assert p[..., 1].max() > 370.0  # ... and the operator did drive the object to the edge
    for name in ("elbow_bar", "wall", "table", "fov", "joints"):
        assert s[f"/fixture/{name}"]["violation"].max() <= 1e-6, name


def test_orientation_guide_gives_way_with_proportional_feedback(tracking) -> None:
    sc, s = tracking
    o, band = s["/fixture/orientation"], s["/fixture/fov"]
    t = s["/position"]["t"]
    e = o["violation"]
    F = np.linalg.norm(o["F"], axis=1)
    ph1 = t < 5.3
    assert e[ph1].max() > 0.3  # the guide gave way to keep the object in view ...
    assert F[ph1].max() > 2.0  # ... and the operator felt it
    # at rest against the band (the hold) the slack of (2.35) is K_P e: the feedback
    # J^{T+} a^T K_S w grows with the violation
    hold = (t > 3.3) & (t < 3.8)
    assert band["active"][hold].all() and o["active"][hold].all()
    Fh, eh = F[hold], e[hold]
    assert np.all(Fh > 0)
    # proportional: F / e nearly constant over the hold, and over the growth phase F rises with e
    ratio = Fh / eh
    assert ratio.std() < 0.1 * ratio.mean(), (ratio.mean(), ratio.std())
    grow = (t > 1.0) & (t < 3.3) & o["active"]
    assert np.corrcoef(F[grow], e[grow])[0, 1] > 0.8
    # K_S w: the guide's force vanishes whenever its equation is met, even off the reference
    back = (t > 4.6) & (t < 5.3) & ~o["active"]
    assert back.any() and np.all(F[back] == 0.0) and e[back].max() > 0.05


def test_elbow_bar_is_kept_by_redundancy_without_feedback(tracking) -> None:
    """Fig. 2.5 bottom: the elbow reaches the bar, no force is felt from it."""
    _, s = tracking
    elbow = s["/fixture/elbow_bar"]
    assert elbow["active"].sum() / 250 > 0.5
    assert np.linalg.norm(elbow["F"], axis=1).max() < 1e-3
    wall = s["/fixture/wall"]
    assert wall["active"].any() and np.linalg.norm(wall["F"], axis=1).max() > 5.0
