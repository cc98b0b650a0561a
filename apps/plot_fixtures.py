"""The chapter-2 figure of ``teleop plot``: virtual fixtures of a ``position`` slave (Figs. 2.4-2.6).

Drawn when the slave log has ``/position`` and ``/fixture/<name>`` topics. Panels,
sharing the time axis:

1. slave TCP position x, y, z [m] (``/position`` ``x``) with the mapped master reference
   (``x_des``, dashed) — Fig. 2.4 and Fig. 2.5 top;
2. XYZ Euler angles over their reference Φ/Φ_ref of each orientation guide — Fig. 2.5
   middle (only with an ``orientation`` fixture);
3. the coordinate of each half-space fixture (wall, table, elbow) with its bound —
   Fig. 2.5 bottom;
4. image features u and 5. v of each image band with the band's bounds — Fig. 2.6 top
   and middle (only with an ``image_band`` fixture);
6. feedback force by fixture |F_i| and the total |F_v,m| (``/slave/state`` ``F_e``), and
   the force applied at the master when its log is given — Fig. 2.4 bottom, Fig. 2.6
   bottom.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["build_fixture_figure", "has_fixtures"]


def has_fixtures(log: Any) -> bool:
    """The log is a ``position`` slave's with fixture topics."""
    return "/position" in log.topics and any(k.startswith("/fixture/") for k in log.topics)


def _bounds(log: Any, name: str) -> dict[str, float]:
    """``u_min`` ... ``v_max`` of an image band, from the resolved scenario in the log's metadata."""
    import json

    try:
        sc = json.loads(log.metadata.get("scenario", {}).get("resolved", "{}"))
    except ValueError:
        return {}
    for f in sc.get("slave", {}).get("fixtures", []):
        if f.get("name") == name and "lower" in f and "upper" in f:
            (u0, v0), (u1, v1) = f["lower"], f["upper"]
            return {"u_min": u0, "v_min": v0, "u_max": u1, "v_max": v1}
    return {}


def build_fixture_figure(slave: Any, master: Any | None = None) -> Figure:
    """Figs. 2.4-2.6 from a ``position`` slave log (and optionally the master's)."""
    pos = slave.topics["/position"]
    fx = {k.removeprefix("/fixture/"): v for k, v in slave.topics.items() if k.startswith("/fixture/")}
    orient = [n for n, c in fx.items() if len(c.get("value", ())) and np.asarray(c["value"]).shape[1] == 6
              and str(c["unit"][0]) == "rad"]
    bands = [n for n, c in fx.items() if len(c.get("unit", ())) and str(c["unit"][0]) == "px"]
    planes = [n for n, c in fx.items() if len(c.get("unit", ())) and str(c["unit"][0]) == "m"]
    n = 3 + bool(orient) + 2 * bool(bands)
    fig = Figure(figsize=(10.0, 2.3 * n + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0])
    t = pos["t"]
    ax = axes.pop(0)
    for i, (lab, col) in enumerate(zip("xyz", ("tab:blue", "tab:orange", "tab:green"))):
        ax.plot(t, pos["x"][:, i], color=col, label=f"slave {lab}")
        ax.plot(t, pos["x_des"][:, i], color=col, linestyle="--", linewidth=0.8, label=f"reference {lab}")
    ax.set_ylabel("TCP position [m]")
    if orient:
        ax = axes.pop(0)
        for name in orient:
            v = np.asarray(fx[name]["value"], dtype=float)
            ref = np.where(np.abs(v[:, 3:]) > 1e-6, v[:, 3:], 1.0)
            for i, lab in enumerate(("phi", "theta", "psi")):
                ax.plot(fx[name]["t"], v[:, i] / ref[:, i], label=f"{lab}/ref ({name})")
        ax.set_ylabel("Euler / reference [-]")
    ax = axes.pop(0)
    for name in planes:
        c = fx[name]
        ax.plot(c["t"], np.asarray(c["value"], dtype=float)[:, 0], label=f"{name}: n·p [m]")
    ax.set_ylabel("fixture coordinate [m]")
    ax.set_title("half-space fixtures (wall, table, elbow vs bar): the point's coordinate along the normal",
                 fontsize=8)
    if bands:
        au, av = axes.pop(0), axes.pop(0)
        for name in bands:
            p = np.asarray(fx[name]["value"], dtype=float).reshape(len(fx[name]["t"]), -1, 2)
            for k in range(p.shape[1]):
                au.plot(fx[name]["t"], p[:, k, 0], linewidth=0.9, label=f"u{k + 1}")
                av.plot(fx[name]["t"], p[:, k, 1], linewidth=0.9, label=f"v{k + 1}")
            b = _bounds(slave, name)
            for axx, key in ((au, "u"), (av, "v")):
                for bound in (b.get(f"{key}_min"), b.get(f"{key}_max")):
                    if bound:
                        axx.axhline(float(bound), color="0.3", linestyle=":", linewidth=1.2)
        au.set_ylabel("features u [px]")
        av.set_ylabel("features v [px]")
    ax = axes.pop(0)
    for name, c in fx.items():
        F = np.linalg.norm(np.asarray(c["F"], dtype=float), axis=1)
        if F.max() > 1e-6:
            ax.plot(c["t"], F, label=f"|F| {name}")
    st = slave.topics.get("/slave/state")
    if st is not None and len(st.get("t", ())):
        ax.plot(st["t"], np.linalg.norm(st["F_e"], axis=1), color="k", linewidth=0.8, linestyle="--",
                label=r"total $|F_{v,m}|$")
    if master is not None and "/master/state" in master.topics:
        m = master.topics["/master/state"]
        ax.plot(m["t"], np.linalg.norm(m["F_fb"], axis=1), color="tab:red", linewidth=0.8,
                label=r"at the master $|k_f F_{v,m}^d|$")
    ax.set_ylabel("feedback force [N]")
    ax.set_xlabel("time [s]")
    for a in fig.axes:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=7, ncol=3)
    fig.suptitle(f"{slave.metadata.get('scenario', {}).get('name', '')} · virtual fixtures (Figs. 2.4-2.6)",
                 fontsize=10)
    return fig
