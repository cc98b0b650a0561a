"""``summary.json`` of a two-process run, from the stations' MCAP logs and reports."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from teleop.common.analysis.metrics import run_metrics
from teleop.common.runtime.mcaplog import read_arrays
from teleop.common.scenario.config import Scenario

__all__ = ["BASELINE_DIR", "delay_stats", "fixture_summary", "operator_energy", "summarize_run",
           "teleop_assistance_summary", "vision_summary"]

#: where ``teleop demo`` puts the comparison run without the assistance of ``[master.assist]``
BASELINE_DIR = "without_assist"


def delay_stats(rx: dict[str, np.ndarray]) -> dict[str, Any]:
    """Statistics of injected and measured one-way delays of delivered packets [s]."""
    if not rx:
        return {"delivered": 0}
    ev = rx["event"]
    sel = ev == "delivered"
    out: dict[str, Any] = {"delivered": int(sel.sum())}
    for name in ("injected_delay", "measured_delay"):
        x = rx[name][sel].astype(float)
        x = x[np.isfinite(x)]
        if x.size:
            out[name] = {"min": float(x.min()), "mean": float(x.mean()), "p50": float(np.percentile(x, 50)),
                         "p99": float(np.percentile(x, 99)), "max": float(x.max())}
    for e in ("dropped", "rejected", "overtaken", "duplicate"):
        out[e] = int((ev == e).sum())
    return out


def fixture_summary(topics: dict[str, dict[str, np.ndarray]], dt: float) -> dict[str, Any]:
    """``fixtures`` and ``feedback`` of summary.json from the slave's ``/fixture/<name>`` and
    ``/slave/state`` columns (the ``position`` slave, chapter 2); empty without fixtures.

    ``fixtures[name]``: kind (hard|soft), unit (m|rad|px), max_violation (of the measured
    arm, in that unit), active_s (seconds a hard row binds / a soft row is violated),
    max_feedback_N (largest norm of its contribution to F_v,m). ``feedback``: the largest
    |F_v,m| while no fixture is active (free motion) and its mean while one is.
    """
    names = sorted(k for k in topics if k.startswith("/fixture/") and len(topics[k].get("t", ())))
    if not names:
        return {}
    fixtures: dict[str, Any] = {}
    any_active = None
    for topic in names:
        c = topics[topic]
        active = np.asarray(c["active"], dtype=bool)
        any_active = active.copy() if any_active is None else any_active | active
        F = np.linalg.norm(np.asarray(c["F"], dtype=float), axis=1)
        fixtures[topic.removeprefix("/fixture/")] = {
            "kind": "hard" if bool(c["hard"][0]) else "soft", "unit": str(c["unit"][0]),
            "max_violation": float(np.max(c["violation"])), "active_s": float(active.sum() * dt),
            "max_feedback_N": float(F.max())}
    state = topics.get("/slave/state", {})
    feedback: dict[str, Any] = {}
    if state and any_active is not None and len(state.get("F_e", ())) == any_active.size:
        Fe = np.linalg.norm(np.asarray(state["F_e"], dtype=float), axis=1)
        free, contact = Fe[~any_active], Fe[any_active]
        feedback = {"free_motion_max_N": float(free.max()) if free.size else 0.0,
                    "contact_mean_N": float(contact.mean()) if contact.size else 0.0}
    return {"fixtures": fixtures, "feedback": feedback}


def vision_summary(topics: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """``vision`` of summary.json from the ``dual_arm`` slave's ``/vision`` topic (chapter 5).

    ``occluded_frames``: ticks in which the occluder hides the tool point or the goal's
    top centre, judged by ray casting in the MuJoCo scene (``mj_ray``), not by the
    controller's features; ``fov_violations``: ticks after the first switch out of S_S in
    which the tool point or the goal centroid lies outside the image (the tool may start
    outside, Sec. 5.4.1); ``states_visited`` (in order, repeats collapsed),
    ``transitions`` [[t, from, to], ...], ``goal_reached`` (the tool within the goal
    radius of the goal's top at some tick), ``time_to_goal_s``, ``tracking_rms`` (of the
    camera-frame tool velocity against the commanded one [m/s], while teleoperated).
    """
    c = topics.get("/vision")
    if not c or not len(c.get("t", ())):
        return {}
    t = np.asarray(c["t"], dtype=float)
    st = [str(x) for x in c["state"]]
    hidden = np.asarray(c["hidden_tool"], dtype=bool) | np.asarray(c["hidden_goal"], dtype=bool)
    started = np.array([x != "S_S" for x in st])
    after = np.maximum.accumulate(started) if started.size else started
    fov_bad = after & ~np.asarray(c["in_fov"], dtype=bool)
    visited: list[str] = []
    transitions: list[list[Any]] = []
    for i, x in enumerate(st):
        if not visited or visited[-1] != x:
            if visited:
                transitions.append([float(t[i]), visited[-1], x])
            visited.append(x)
    reached = np.asarray(c["goal_reached"], dtype=bool)
    tele = after
    vm = np.asarray(c["v_m_c"], dtype=float)[tele]
    vs = np.asarray(c["v_s_c"], dtype=float)[tele]
    rms = float(np.sqrt(np.mean(np.sum((vm - vs) ** 2, axis=1)))) if vm.size else float("nan")
    return {"vision": {
        "occluded_frames": int(hidden.sum()), "fov_violations": int(fov_bad.sum()),
        "states_visited": visited, "transitions": transitions, "goal_reached": bool(reached.any()),
        "time_to_goal_s": float(t[np.argmax(reached)]) if reached.any() else None,
        "tracking_rms": rms,
        "min_goal_distance_m": float(np.min(c["goal_distance"]))}}


def _time_base(reports: dict[str, Any]) -> dict[str, Any]:
    """The run's common time base: the slave's clock offset to the master's and its
    uncertainty (the bound of the best ping-pong), and the common start instant."""
    tb = reports["slave"].get("time_base")
    if not tb:
        return {}
    return {"offset_s": tb["offset_ns"] * 1e-9, "uncertainty_s": tb["uncertainty_ns"] * 1e-9,
            "rtt_s": tb["rtt_ns"] * 1e-9, "exchanges": tb["exchanges"],
            "start_unix_ns": tb["start_ns"], "offset": "slave clock - master clock",
            "log_time": "Unix epoch ns" if reports["slave"].get("clock") == "realtime" else "run time"}


def operator_energy(state: dict[str, np.ndarray], dt: float) -> dict[str, float]:
    """The operator's expended energy on the master: the positive work of F_h on x_m'
    [J], the master's path length [m] and their ratio [J/m] (as Sec. 6.4 measures the
    hands-on subjects)."""
    F, v = np.asarray(state["F_h"], dtype=float), np.asarray(state["v_m"], dtype=float)
    F, v = F.reshape(len(F), -1), v.reshape(len(v), -1)
    energy = float(np.clip(np.sum(F * v, axis=1), 0.0, None).sum() * dt)
    path = float(np.linalg.norm(v, axis=1).sum() * dt)
    return {"energy": energy, "path": path, "energy_per_length": energy / max(path, 1e-12)}


def teleop_assistance_summary(scenario: Scenario, with_dir: str | Path, without_dir: str | Path) -> dict[str, Any]:
    """``assistance`` of summary.json for a teleoperation run with ``[master.assist]``: the
    operator's energy per unit path length with and without the assistance (the second
    run has ``master.assist.enabled = false``), the reduction [%], and what the estimator did."""
    dt = scenario.master.period_ns * 1e-9
    runs = {}
    for tag, d in (("with", with_dir), ("without", without_dir)):
        m = read_arrays(Path(d) / "master.mcap", ["/master/state", "/master/assist"])
        runs[tag] = (operator_energy(m["/master/state"], dt), m.get("/master/assist", {}))
    (e1, a1), (e0, _) = runs["with"], runs["without"]
    out: dict[str, Any] = {"kind": "teleoperation master", "with": e1, "without": e0,
                           "reduction_percent": round(100.0 * (1.0 - e1["energy_per_length"] / e0["energy_per_length"]), 3),
                           "energy_per_length_unit": "J/m (positive work of the operator's force on the master "
                                                     "over the master's path length)",
                           "goals_slave": [list(g) for g in scenario.master.assist.goals],
                           "without_run": str(Path(without_dir))}
    if a1:
        goal, est = np.asarray(a1["goal"]), np.asarray(a1["estimated"], dtype=bool)
        F_a = np.asarray(a1["F_a"], dtype=float)
        out["estimated_goal_fraction"] = {f"G{g}": round(float(np.mean(goal[est] == g)), 4)
                                          for g in range(len(scenario.master.assist.goals) + 1)} if est.any() else {}
        out["max_assist_force"] = float(np.linalg.norm(F_a, axis=1).max()) if F_a.size else 0.0
        out["mean_alpha"] = float(np.mean(np.asarray(a1["alpha"])[est])) if est.any() else 0.0
    return out


def summarize_run(scenario: Scenario, out_dir: str | Path) -> dict[str, Any]:
    """Builds (and writes) ``out_dir/summary.json`` from master/slave logs and reports."""
    out = Path(out_dir)
    m = read_arrays(out / "master.mcap", ["/master/state", "/channel/rx"])
    s = read_arrays(out / "slave.mcap")
    reports = {role: json.loads((out / f"{role}.json").read_text()) for role in ("master", "slave")}
    metrics = run_metrics(scenario, m["/master/state"], s["/slave/state"])
    summary = {
        "scenario": scenario.scenario.name,
        "clock": scenario.scenario.clock,
        "scheme": scenario.scheme_name,
        "duration_s": scenario.scenario.duration,
        "steps": {role: reports[role]["loop"]["steps"] for role in reports},
        "deadline_misses": {role: reports[role]["loop"]["deadline_misses"] for role in reports},
        "loop": {role: reports[role]["loop"] for role in reports},
        "time_base": _time_base(reports),
        "packets": {
            "master_to_slave": {"sent": reports["master"]["channel"]["sent"],
                                **{k: reports["slave"]["channel"][k] for k in
                                   ("received", "delivered", "dropped", "superseded", "rejected", "duplicate", "overtaken")}},
            "slave_to_master": {"sent": reports["slave"]["channel"]["sent"],
                                **{k: reports["master"]["channel"][k] for k in
                                   ("received", "delivered", "dropped", "superseded", "rejected", "duplicate", "overtaken")}},
        },
        "delay": {"master_to_slave": delay_stats(s["/channel/rx"]),
                  "slave_to_master": delay_stats(m["/channel/rx"])},
        "watchdog_trips": {role: reports[role]["channel"]["watchdog_trips"] for role in reports},
        "max_contact_force_N": metrics["max_contact_force"],
        "free_motion_tracking_rms_m": metrics["free_motion_tracking_rms"],
        "metrics": metrics,
    }
    summary.update(fixture_summary(s, 1.0 / scenario.slave.rate))
    summary.update(vision_summary(s))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
