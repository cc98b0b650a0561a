"""Figures of ``teleop tune``: thesis Figs. 4.1-4.3 for a given tuning.

Each function returns a :class:`matplotlib.figure.Figure` built without pyplot (no
global state, no display); the caller saves it. PNG output uses the Agg renderer.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from numpy.typing import NDArray
from teleop.common.analysis.llewellyn import (
    ImpedanceParams,
    critical_stiffness,
    crossing_frequency,
    frequency_grid,
    llewellyn_lambda,
)
from teleop.common.analysis.transparency import (
    transmitted_impedance_free,
    transmitted_impedance_rigid,
)

__all__ = ["lambda_figure", "sensitivity_figure", "transparency_figure"]


def _display_grid(params: ImpedanceParams, d: float) -> NDArray[np.float64]:
    """The analysis grid cut to the band where Lambda does something visible."""
    w = frequency_grid(params, d)
    w_n = math.sqrt(params.Ks / params.Ms) if params.Ks > 0 else params.Ds / params.Ms
    hi = 30.0 * max(crossing_frequency(params), w_n, 1.0 / params.tau if params.tau > 0 else 0.0)
    return w[(w >= w_n * 1e-2) & (w <= hi)]


def _mark(ax: Axes, omega: float, label: str, style: str) -> None:
    if omega > 0.0 and math.isfinite(omega):
        ax.axvline(omega, color="0.4", linestyle=style, linewidth=0.8, label=label)


def lambda_figure(params: ImpedanceParams, round_trip_delay: float) -> Figure:
    """Lambda(w) without (4.22) and with (4.28) the force filter, as Fig. 4.1.

    Each panel compares the tuning with the same tuning whose K_s violates (4.24)
    (K_s = 1.5 K_c), and marks the slave natural frequency and w_0.
    """
    d = round_trip_delay
    k_c = critical_stiffness(params, d, tau=0.0)
    bad = params.replace(Ks=1.5 * k_c) if math.isfinite(k_c) else params
    w = _display_grid(params, d)
    fig = Figure(figsize=(11, 4.2))
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.13, top=0.85, wspace=0.08)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, filtered, title in (
        (axes[0], False, "without force filter (4.22)"),
        (axes[1], True, f"with filter tau = {params.tau:.4g} s (4.28)"),
    ):
        ax.semilogx(w, llewellyn_lambda(params, w, d, filtered=filtered), lw=0.9,
                    label=f"tuning, Ks = {params.Ks:.4g} N/m")
        ax.semilogx(w, llewellyn_lambda(bad, w, d, filtered=filtered), lw=0.7, alpha=0.8,
                    label=f"Ks = {bad.Ks:.4g} N/m = 1.5 K_c (violates (4.24))")
        ax.axhline(0.0, color="k", lw=0.6)
        _mark(ax, math.sqrt(params.Ks / params.Ms), "natural freq. sqrt(Ks/Ms)", ":")
        _mark(ax, crossing_frequency(params), "w_0 (4.26)", "--")
        ax.set_title(title)
        ax.set_xlabel("w [rad/s]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("Lambda(w) [-]")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"Llewellyn absolute stability, round trip {d:g} s (cf. thesis Fig. 4.1)")
    return fig


_SENSITIVITY = (("Dm", "N s/m"), ("Ms", "kg"), ("Ds", "N s/m"), ("Ks", "N/m"),
                ("kp", "-"), ("kf", "-"))


def sensitivity_figure(
    params: ImpedanceParams, round_trip_delay: float, percent: float = 30.0
) -> Figure:
    """Unfiltered Lambda (4.22) with each parameter varied by +-``percent`` %, as Fig. 4.2.

    Each curve's high-frequency crossing w_0 (4.26) is marked in its colour.
    """
    d = round_trip_delay
    w = _display_grid(params, d)
    fig = Figure(figsize=(13, 7))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.08, top=0.9, wspace=0.08, hspace=0.2)
    axes = fig.subplots(2, 3, sharex=True, sharey=True).ravel()
    for ax, (name, unit) in zip(axes, _SENSITIVITY):
        nominal = getattr(params, name)
        for factor, color in ((1.0 - percent / 100.0, "tab:blue"), (1.0, "k"),
                              (1.0 + percent / 100.0, "tab:red")):
            p = params.replace(**{name: nominal * factor})
            ax.semilogx(w, llewellyn_lambda(p, w, d, filtered=False), color=color, lw=0.7,
                        alpha=0.85, label=f"{name} = {nominal * factor:.4g} {unit}".rstrip(" -"))
            w0 = crossing_frequency(p)
            if w0 > 0.0:
                ax.axvline(w0, color=color, ls="--", lw=0.8)
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.set_title(f"{name} +-{percent:g} %")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(True, alpha=0.3)
    for ax in axes[3:]:
        ax.set_xlabel("w [rad/s]")
    for ax in axes[::3]:
        ax.set_ylabel("Lambda(w) [-]")
    fig.suptitle(f"Sensitivity of Lambda (4.22), dashed: w_0 (4.26); round trip {d:g} s "
                 "(cf. thesis Fig. 4.2)")
    return fig


def transparency_figure(
    params: ImpedanceParams,
    round_trip_delay: float,
    scales: tuple[float, ...] = (1.0 / 3.0, 1.0, 3.0),
) -> Figure:
    """|Z_t| in free motion (4.34) and against a rigid environment (4.35), as Fig. 4.3.

    The slave impedance is scaled by each factor in ``scales``; left without, right
    with the force filter.
    """
    d = round_trip_delay
    w_n = math.sqrt(params.Ks / params.Ms) if params.Ks > 0 else params.Ds / params.Ms
    chars = [w_n, params.Dm / params.Mm, 1.0 / params.tau if params.tau > 0 else w_n]
    w = np.geomspace(min(chars) * 1e-2, max(chars) * 1e2, 2000)
    fig = Figure(figsize=(11, 4.2))
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.13, top=0.85, wspace=0.08)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, tau, title in ((axes[0], 0.0, "without force filter"),
                           (axes[1], params.tau, f"with filter tau = {params.tau:.4g} s")):
        base = params.replace(tau=tau)
        ax.loglog(w, np.abs(transmitted_impedance_free(base, w)), "k", lw=1.2,
                  label="free motion |Z_t0| = |Z_m| (4.34)")
        for scale in scales:
            p = base.scaled_slave(scale)
            ax.loglog(w, np.abs(transmitted_impedance_rigid(p, w, d)), lw=0.9,
                      label=f"rigid |Z_t,inf| (4.35), Z_s x {scale:.3g}")
        ax.set_title(title)
        ax.set_xlabel("w [rad/s]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("|Z_t(jw)| [N s/m]")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Transmitted impedance, round trip {d:g} s (cf. thesis Fig. 4.3)")
    return fig
