"""The chapter-6 picture of ``teleop plot`` for a master with ``[master.assist]`` (its
``/master/assist`` topic), like Figs. 6.11-6.12 at a teleoperation master: the goal
probabilities the networks give (G0..G3), the arbitration alpha (6.13) and the estimated
goal, and the assistance velocity x'_a (6.9) and force F_a the master renders, with the
operator's force F_h."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["build_assist_figure", "has_assist"]


def has_assist(log: Any) -> bool:
    """The log is a master's with the intent-based assistance (it has ``/master/assist``)."""
    return "/master/assist" in log.topics and len(log.topics["/master/assist"].get("t", ())) > 0


def build_assist_figure(log: Any) -> Figure:
    """Probabilities and alpha, then |x'_a|, |F_a| and |F_h| over time, from the master log."""
    c = log.topics["/master/assist"]
    t = np.asarray(c["t"], float)
    est = np.asarray(c["estimated"], bool)
    p = np.asarray(c["p"], float)
    fig = Figure(figsize=(9, 7))
    FigureCanvasAgg(fig)
    a1, a2, a3 = fig.subplots(3, 1, sharex=True)
    for k in range(p.shape[1]):
        a1.plot(t[est], p[est, k], label=f"G{k}")
    a1.set_ylabel("p (networks)")
    a1.legend(fontsize=8, ncol=p.shape[1], loc="upper right")
    a1.set_title("Operator intent at the master: goal probabilities, arbitration (6.13), assistance (6.9)")
    a2.plot(t[est], np.asarray(c["alpha"], float)[est], label="alpha (6.13)")
    goal = np.asarray(c["goal"], float)
    a2.plot(t, np.where(goal >= 0, goal / max(1, p.shape[1] - 1), np.nan), ".", ms=1, label="estimated goal / 3")
    a2.set_ylabel("alpha [-]")
    a2.set_ylim(-0.05, 1.05)
    a2.legend(fontsize=8, loc="upper right")
    a3.plot(t, np.linalg.norm(np.asarray(c["F_a"], float), axis=1), label="|F_a| assistance [N]")
    st = log.topics.get("/master/state", {})
    if "F_h" in st:
        F_h = np.asarray(st["F_h"], float).reshape(len(st["t"]), -1)
        a3.plot(st["t"], np.linalg.norm(F_h, axis=1), lw=0.8, label="|F_h| operator [N]")
    ax = a3.twinx()
    ax.plot(t, np.linalg.norm(np.asarray(c["v_a"], float), axis=1), "--", color="C3", lw=0.8)
    ax.set_ylabel("|x'_a| [m/s] (dashed)")
    a3.set_ylabel("force [N]")
    a3.set_xlabel("t [s]")
    a3.legend(fontsize=8, loc="upper left")
    for a in (a1, a2, a3):
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig
