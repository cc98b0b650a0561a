"""``teleop plot``: master/slave MCAP logs as a figure like thesis Fig. 4.4 (and 4.5).

Panels, top to bottom, sharing the time axis (the ``t`` field of each message [s]):

1. positions [m]: master ``x_m`` (``/master/state``), slave ``x_s`` and, if logged,
   the slave's reference ``k_p x_m^d`` (``/slave/state`` ``x_ref``); the wall
   position from the ``"station"`` metadata ``wall_x`` as a horizontal line; watchdog
   trips (``/watchdog`` ``event == "trip"``) as vertical lines;
2. forces [N]: contact force ``F_e`` (slave) and the delayed feedback force ``F_fb``
   actually applied at the master (thesis :math:`k_f F_e^d`, filtered or not);
3. energies [J], only when a ``/scheme`` topic carries ``E_*`` fields (time-domain
   passivity: ``E_obs_m``, ``E_obs_s``, ``E_diss_m``, ``E_diss_s`` ..., like Fig. 4.5
   right);
4. TDP controller action (alpha, beta: fractions of the signal removed, in [0, 1]), only
   when ``/scheme`` carries ``alpha`` or ``beta``;
5. arm stations (a log with an ``/arm`` topic, the slave's when both have one): the
   torques of one joint, ``--joint`` (0-based, default 3: the fourth joint of
   Fig. 4.8): the total motor torque applied (``tau_applied``) and the plant's true
   friction (``tau_friction``) [N m];
6. arm stations: that joint's auxiliary controls, nominal ``v0`` and sliding-mode
   ``v_smc`` [rad/s^2] (Fig. 4.8's "auxiliary control comparison").

With arm logs, panels 1-2 are Figs. 4.7/4.9 (positions; contact force and the
delayed filtered feedback) and panels 5-6 are Fig. 4.8.

A log is identified as master or slave by its ``"station"`` metadata ``role``, or else
by the state topic it holds. ``wall_x`` is either a number (the wall along axis
``wall_axis`` of the same record, default 0) or a JSON list with one entry per axis
(``null`` where there is no wall).

Array fields (shape (N, dof)) are drawn for one Cartesian axis, ``--axis``.

Given the output folder (or ``summary.json``) of a hands-on experiment (thesis Sec. 6.4,
``teleop demo -s deploy/scenarios/sec6_4_assist.toml``), it draws Figs. 6.10-6.13 again
from subject 0's saved logs and the summary (:mod:`teleop.intent_plots`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from teleop.common.errors import TeleopError
from teleop.common.runtime.mcaplog import read_arrays, read_metadata

__all__ = [
    "PlotError",
    "StationLog",
    "add_arguments",
    "build_figure",
    "load_log",
    "plot_logs",
    "run",
]

ROLES = ("master", "slave")
_STATE_TOPIC = {"master": "/master/state", "slave": "/slave/state"}
_COLORS = {"master": "tab:blue", "slave": "tab:orange"}
_STYLE = {"master": "-", "slave": "--"}  # scheme panels: one colour per field


class PlotError(TeleopError, ValueError):
    """A log cannot be plotted as asked.

    Attributes:
        path: the offending file (``""`` if the problem is not one file's).
    """

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


@dataclass(frozen=True)
class StationLog:
    """One station's log, loaded.

    Attributes:
        path: the MCAP file.
        role: ``"master"`` or ``"slave"``.
        metadata: metadata records, name -> {key: value}.
        topics: topic -> columns (see :func:`teleop.common.runtime.mcaplog.read_topic_arrays`).
    """

    path: Path
    role: str
    metadata: dict[str, dict[str, str]] = field(repr=False)
    topics: dict[str, dict[str, np.ndarray]] = field(repr=False)

    def __repr__(self) -> str:
        return f"StationLog({str(self.path)!r}, role={self.role!r}, topics={sorted(self.topics)})"

    @property
    def station(self) -> dict[str, str]:
        """The ``"station"`` metadata record ({} if absent)."""
        return self.metadata.get("station", {})

    def times(self, topic: str) -> np.ndarray:
        """Times [s] of a topic's messages: its ``t`` field, else the log time less the
        log's time origin (real-time logs have absolute log times). Shape (N,)."""
        cols = self.topics[topic]
        if "t" in cols:
            return cols["t"]
        origin = int(self.metadata.get("clock", {}).get("log_time_origin_ns", "0") or 0)
        return cols["log_time"] - origin * 1e-9


def load_log(path: str | Path) -> StationLog:
    """Reads a station log (complete, or truncated by a killed process).

    Raises:
        PlotError: no such file, or neither master nor slave can be told.
        McapLogError: not an MCAP file, or corrupted.
        OSError: the file cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise PlotError(path, "no such file")
    metadata = read_metadata(path)
    topics = read_arrays(path)
    role = metadata.get("station", {}).get("role", "")
    if role not in ROLES:
        by_topic = [r for r in ROLES if _STATE_TOPIC[r] in topics]
        if len(by_topic) != 1:
            raise PlotError(
                path,
                f"cannot tell master from slave: station role {role!r}, "
                f"topics {sorted(topics)}",
            )
        role = by_topic[0]
    return StationLog(path, role, metadata, topics)


def _component(values: np.ndarray, axis: int, what: str, path: Path) -> np.ndarray:
    """The ``axis`` column of an (N, dof) array, or an (N,) array as it is."""
    if values.ndim == 1:
        return values
    if values.shape[1] == 0 and values.shape[0] == 0:
        return np.zeros(0)
    if not 0 <= axis < values.shape[1]:
        raise PlotError(path, f"--axis {axis} out of range: {what} has {values.shape[1]} axes")
    return values[:, axis]


def _wall(station: dict[str, str], axis: int) -> float | None:
    """Wall position [m] along ``axis`` from a ``"station"`` record, None if none."""
    raw = station.get("wall_x")
    if raw is None:
        return None
    try:
        value = json.loads(raw)
        wall_axis = int(station.get("wall_axis", "0"))
    except ValueError:
        return None
    if isinstance(value, list):
        value = value[axis] if axis < len(value) else None
    elif wall_axis != axis:
        value = None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


class _Panel:
    """Draws the named fields of one topic of several logs on one axes."""

    def __init__(self, ax: Axes, axis: int, tmin: float | None, tmax: float | None) -> None:
        self.ax = ax
        self.axis = axis
        self.tmin = -math.inf if tmin is None else tmin
        self.tmax = math.inf if tmax is None else tmax
        self.lines = 0

    def draw(self, log: StationLog, topic: str, name: str, label: str, **style: object) -> bool:
        cols = log.topics.get(topic)
        if cols is None or name not in cols:
            return False
        t = log.times(topic)
        y = _component(cols[name], self.axis, f"{topic} {name}", log.path)
        keep = (t >= self.tmin) & (t <= self.tmax)
        self.ax.plot(t[keep], y[keep], label=label, **style)
        self.lines += 1
        return True


def build_figure(
    logs: Sequence[StationLog],
    *,
    axis: int = 0,
    tmin: float | None = None,
    tmax: float | None = None,
    joint: int = 3,
) -> Figure:
    """The figure of a set of station logs (at most one master and one slave).

    Args:
        logs: loaded logs.
        axis: Cartesian axis drawn for array fields.
        joint: joint drawn in the arm panels (0-based), when a log has ``/arm``.
        tmin: start of the time window [s] (None: from the start).
        tmax: end of the time window [s] (None: to the end).

    Returns:
        A figure with 2 to 4 axes (positions, forces, [energies], [TDP damping]), on
        an Agg canvas.

    Raises:
        PlotError: no log, two logs of one role, a bad window or axis.
    """
    if not logs:
        raise PlotError("", "no log given")
    by_role: dict[str, StationLog] = {}
    for log in logs:
        if log.role in by_role:
            raise PlotError(log.path, f"a second {log.role} log (first: {by_role[log.role].path})")
        by_role[log.role] = log
    if tmin is not None and tmax is not None and tmin >= tmax:
        raise PlotError("", f"--tmin {tmin} must be below --tmax {tmax}")
    ordered = [by_role[r] for r in ROLES if r in by_role]

    scheme_fields = {
        name
        for log in ordered
        for name in log.topics.get("/scheme", {})
        if name not in ("t", "log_time")
    }
    energies = sorted(n for n in scheme_fields if n.startswith("E_"))
    dampings = [n for n in ("alpha", "beta") if n in scheme_fields]
    arm_logs = [log for log in reversed(ordered) if "/arm" in log.topics]
    arm = arm_logs[0] if arm_logs else None  # the slave's when both are arms
    n_panels = 2 + bool(energies) + bool(dampings) + 2 * (arm is not None)

    fig = Figure(figsize=(10.0, 2.6 * n_panels + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_panels, 1, sharex=True, squeeze=False)[:, 0]
    panels = [_Panel(ax, axis, tmin, tmax) for ax in axes]

    master, slave = by_role.get("master"), by_role.get("slave")
    pos, force = panels[0], panels[1]
    if master is not None:
        pos.draw(master, "/master/state", "x_m", r"master $x_m$", color=_COLORS["master"])
        force.draw(
            master, "/master/state", "F_fb", r"feedback at master $F_{fb} = k_f F_e^d$",
            color=_COLORS["master"],
        )
    if slave is not None:
        pos.draw(slave, "/slave/state", "x_s", r"slave $x_s$", color=_COLORS["slave"])
        pos.draw(
            slave, "/slave/state", "x_ref", r"slave reference $k_p x_m^d$",
            color=_COLORS["slave"], linestyle="--", linewidth=0.9,
        )
        force.draw(slave, "/slave/state", "F_e", r"contact force $F_e$", color=_COLORS["slave"])

    for log in ordered:
        wall = _wall(log.station, axis)
        if wall is not None:
            pos.ax.axhline(wall, color="0.3", linestyle=":", linewidth=1.2, label=f"wall {wall:g} m")
            break

    for log in ordered:
        events = log.topics.get("/watchdog")
        if events is None or "event" not in events:
            continue
        t = log.times("/watchdog")
        trips = t[(events["event"] == "trip") & (t >= pos.tmin) & (t <= pos.tmax)]
        for i, trip in enumerate(trips):
            label = f"watchdog trip ({log.role})" if i == 0 else None
            for ax in axes:
                ax.axvline(trip, color="tab:red", linewidth=0.8, alpha=0.6,
                           label=label if ax is pos.ax else None)

    extra = panels[2:]
    if energies:
        panel = extra.pop(0)
        for log in ordered:
            for name in energies:
                panel.draw(log, "/scheme", name, f"{name} ({log.role})", linestyle=_STYLE[log.role])
        panel.ax.set_ylabel("energy [J]")
        panel.ax.set_title("time-domain passivity: observed and dissipated energy", fontsize=9)
    if dampings:
        panel = extra.pop(0)
        for log in ordered:
            for name in dampings:
                panel.draw(log, "/scheme", name, f"{name} ({log.role})", linestyle=_STYLE[log.role])
        panel.ax.set_ylabel("TDP action alpha, beta [-]")
    if arm is not None:
        tq, aux = (_Panel(p.ax, joint, tmin, tmax) for p in extra[:2])
        tq.draw(arm, "/arm", "tau_applied", rf"motor torque $\tau$ ({arm.role})", color="tab:green")
        tq.draw(arm, "/arm", "tau_friction", rf"friction $\tau_f$ ({arm.role})", color="tab:red", linestyle="--")
        aux.draw(arm, "/arm", "v0", r"nominal $v_0$", color="tab:purple")
        aux.draw(arm, "/arm", "v_smc", r"sliding mode $v_{smc}$", color="tab:brown", linestyle="--")
        tq.ax.set_ylabel(f"joint {joint + 1} torque [N m]")
        aux.ax.set_ylabel(f"joint {joint + 1} aux. [rad/s²]")

    pos.ax.set_ylabel("position [m]")
    force.ax.set_ylabel("force [N]")
    axes[-1].set_xlabel("time [s]")
    for panel in panels:
        panel.ax.grid(True, alpha=0.3)
        if panel.ax.get_legend_handles_labels()[0]:
            panel.ax.legend(loc="best", fontsize=8)
    if tmin is not None or tmax is not None:
        axes[-1].set_xlim(tmin, tmax)
    fig.suptitle(_title(ordered, axis), fontsize=10)
    return fig


def _title(logs: Iterable[StationLog], axis: int) -> str:
    name = scheme = ""
    for log in logs:
        name = name or log.metadata.get("scenario", {}).get("name", "")
        scheme = scheme or log.station.get("scheme", "")
    parts = [p for p in (name, f"scheme {scheme}" if scheme else "", f"axis {axis}") if p]
    return " · ".join(parts)


def plot_logs(
    paths: Sequence[str | Path],
    out: str | Path | None = None,
    *,
    axis: int = 0,
    tmin: float | None = None,
    tmax: float | None = None,
    dpi: int = 120,
    joint: int = 3,
) -> Path:
    """Draws station logs to a PNG file.

    Args:
        paths: MCAP files (a master and/or a slave log).
        out: output file; default ``plot.png`` beside the first log.
        axis: Cartesian axis drawn for array fields.
        tmin: start of the time window [s].
        tmax: end of the time window [s].
        dpi: resolution of the image.
        joint: joint of the arm panels (0-based).

    Returns:
        The path written.

    Raises:
        PlotError: a missing file, unidentifiable log, bad window or axis.
        McapLogError: a file that is not MCAP, or corrupted.
        OSError: a file cannot be read or the image written.
    """
    return _plot(paths, out, axis=axis, tmin=tmin, tmax=tmax, dpi=dpi, joint=joint)[0]


def _plot(paths: Sequence[str | Path], out: str | Path | None = None, *, axis: int = 0,
          tmin: float | None = None, tmax: float | None = None, dpi: int = 120, joint: int = 3) -> list[Path]:
    """:func:`plot_logs`, returning every file written: the figure, and for a ``position``
    slave with fixtures (chapter 2) ``<stem>_fixtures.png`` with Figs. 2.4-2.6
    (:mod:`teleop.plot_fixtures`); for a ``dual_arm`` slave (chapter 5)
    ``<stem>_vision.png`` (Fig. 5.8) and the camera view as ``<stem>_frames/*.png`` and
    ``camera.gif`` there (Figs. 5.6-5.7, :mod:`teleop.plot_vision`); for a master with
    ``[master.assist]`` (chapter 6) ``<stem>_assist.png`` (:mod:`teleop.plot_assist`)."""
    from teleop.plot_assist import build_assist_figure, has_assist
    from teleop.plot_fixtures import build_fixture_figure, has_fixtures
    from teleop.plot_vision import build_vision_figure, has_vision, write_camera_frames

    if not paths:
        raise PlotError("", "no log given")
    logs = [load_log(p) for p in paths]
    fig = build_figure(logs, axis=axis, tmin=tmin, tmax=tmax, joint=joint)
    target = Path(out) if out is not None else Path(paths[0]).parent / "plot.png"
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=dpi)
    written = [target]

    def extra(fig_x: Any, suffix: str) -> None:
        """Writes one chapter figure beside the main one, on the same time window."""
        if tmin is not None or tmax is not None:
            fig_x.axes[-1].set_xlim(tmin, tmax)
        path = target.with_name(f"{target.stem}_{suffix}{target.suffix}")
        fig_x.savefig(path, dpi=dpi)
        written.append(path)

    slave = next((log for log in logs if log.role == "slave" and has_fixtures(log)), None)
    if slave is not None:
        master = next((log for log in logs if log.role == "master"), None)
        extra(build_fixture_figure(slave, master), "fixtures")
    vis = next((log for log in logs if log.role == "slave" and has_vision(log)), None)
    if vis is not None:
        extra(build_vision_figure(vis), "vision")
        written += write_camera_frames(vis, target.with_name(f"{target.stem}_frames"))
    assisted = next((log for log in logs if log.role == "master" and has_assist(log)), None)
    if assisted is not None:
        extra(build_assist_figure(assisted), "assist")
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the ``teleop plot`` arguments to ``parser``."""
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap",
                        help="master and/or slave MCAP logs, or the output folder (or summary.json) "
                             "of a hands-on experiment (Sec. 6.4: Figs. 6.10-6.13)")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE.png",
                        help="output image (default: plot.png beside the first log; a hands-on "
                             "experiment: a folder, default its own)")
    parser.add_argument("--axis", type=int, default=0, metavar="N",
                        help="Cartesian axis to draw for array fields (default 0)")
    parser.add_argument("--joint", type=int, default=3, metavar="J",
                        help="arm logs: joint of the torque panels, 0-based (default 3, as Fig. 4.8)")
    parser.add_argument("--tmin", type=float, default=None, metavar="S",
                        help="start of the time window [s]")
    parser.add_argument("--tmax", type=float, default=None, metavar="S",
                        help="end of the time window [s]")


def run(args: argparse.Namespace) -> int:
    """Runs ``teleop plot``; returns 0, or 2 with one message on stderr on error."""
    try:
        if len(args.logs) == 1 and args.logs[0].suffix != ".mcap":
            from teleop.intent_plots import is_experiment_output, replot_experiment

            if is_experiment_output(args.logs[0]):
                for out in replot_experiment(args.logs[0], args.out):
                    print(out)
                return 0
        written = _plot(args.logs, args.out, axis=args.axis, tmin=args.tmin, tmax=args.tmax, joint=args.joint)
    except (TeleopError, OSError) as exc:
        print(f"teleop plot: error: {exc}", file=sys.stderr)
        return 2
    for out in written:
        print(out)
    return 0
