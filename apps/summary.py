"""``summary.json`` of a two-process run, from the stations' MCAP logs and reports."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from teleop.common.analysis.metrics import run_metrics
from teleop.common.runtime.mcaplog import read_arrays
from teleop.common.scenario.config import Scenario

__all__ = ["delay_stats", "summarize_run"]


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


def summarize_run(scenario: Scenario, out_dir: str | Path) -> dict[str, Any]:
    """Builds (and writes) ``out_dir/summary.json`` from master/slave logs and reports."""
    out = Path(out_dir)
    m = read_arrays(out / "master.mcap", ["/master/state", "/channel/rx"])
    s = read_arrays(out / "slave.mcap", ["/slave/state", "/channel/rx"])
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
        "packets": {
            "master_to_slave": {"sent": reports["master"]["channel"]["sent"],
                                **{k: reports["slave"]["channel"][k] for k in
                                   ("received", "delivered", "dropped", "rejected", "duplicate", "overtaken")}},
            "slave_to_master": {"sent": reports["slave"]["channel"]["sent"],
                                **{k: reports["master"]["channel"][k] for k in
                                   ("received", "delivered", "dropped", "rejected", "duplicate", "overtaken")}},
        },
        "delay": {"master_to_slave": delay_stats(s["/channel/rx"]),
                  "slave_to_master": delay_stats(m["/channel/rx"])},
        "watchdog_trips": {role: reports[role]["channel"]["watchdog_trips"] for role in reports},
        "max_contact_force_N": metrics["max_contact_force"],
        "free_motion_tracking_rms_m": metrics["free_motion_tracking_rms"],
        "metrics": metrics,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
