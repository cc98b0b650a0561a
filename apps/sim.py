"""``teleop sim SCENARIO``: run a chapter-3 MPSMC simulation (thesis Sec. 3.7).

Writes into ``--out`` (default ``runs/sim/<scenario>``):

* ``summary.json``: the scenario, and per variant its metrics (errors measured against
  the exact desired dynamics, torques, constraint violations, step times), tick
  status counts and the ``repr`` of the controller that ran; ``thesis``: what the
  thesis says about the scenario (figure, and its number where it gives one) beside
  the measured metric;
* PNG plots (``tasks.png``, ``errors.png``, ``joints.png``, ``torques.png``,
  ``sliding.png``);
* ``sim.mcap``: one JSON-schema channel per variant, ``/sim/<variant>/state``, one
  message per control tick (Foxglove opens it as is).

Unknown scenario names are rejected with the list of known ones (exit status 2).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from teleop.common.errors import ConfigError
from teleop.common.sim.mpsmc_sim import (
    JOINT3_TARGET,
    ORIENTATION_TARGET,
    SCENARIOS,
    TARGET,
    RunResult,
    Scenario,
    compare_with_thesis,
    get_scenario,
    run_scenario,
)

__all__ = ["add_arguments", "run", "write_outputs"]

log = logging.getLogger(__name__)

#: series logged per tick, name -> MCAP field type
_LOGGED = {
    "t": "number", "q": "array", "v": "array", "tau": "array", "tau_req": "array", "x": "array",
    "x_des": "array", "x_ref": "array", "phi": "number", "phi_des": "number", "j3": "array", "j3_des": "array",
    "force": "array", "v0": "array", "vsmc": "array", "sigma_q": "array", "sigma0": "array",
    "residual0": "array", "step_time": "number",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``teleop sim``."""
    parser.add_argument("scenario", help="scenario name; known: " + ", ".join(SCENARIOS))
    parser.add_argument("--out", type=Path, default=None, help="output folder (default runs/sim/<scenario>)")
    parser.add_argument("--duration", type=float, default=None, help="simulated time [s] (default: the scenario's)")
    parser.add_argument("--variants", default=None, help="comma-separated subset of the scenario's variants")
    parser.add_argument("--no-mcap", action="store_true", help="do not write sim.mcap")
    parser.add_argument("--kernel", default="numpy",
                        help="MPSMC kernel: numpy (default) or native (the compiled tick)")
    parser.add_argument("--hierarchy", default="cascade",
                        help="QP hierarchy: cascade (default, chapter 2's multipliers) or daqp (one DAQP call)")


def run(args: argparse.Namespace) -> int:
    """Entry point; returns the exit status."""
    try:
        sc = get_scenario(args.scenario)
        if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
            raise ConfigError("duration", f"must be > 0 [s], got {args.duration}")
        variants = tuple(args.variants.split(",")) if args.variants else None
        results = run_scenario(sc.name, args.duration, variants, kernel=args.kernel, hierarchy=args.hierarchy)
    except ConfigError as exc:
        print(f"teleop sim: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / "sim" / sc.name
    write_outputs(sc, results, out, mcap=not args.no_mcap)
    for name, r in results.items():
        m = r.metrics
        print(
            f"{sc.name} {name:>22}: |x-x_d| max {m['ee_err_max'] * 1e3:8.2f} mm, final {m['ee_err_final'] * 1e3:7.2f} mm; "
            f"|phi-phi_d| final {m['phi_err_final']:.4f} rad; |tau| max {m['tau_max']:7.1f} N m; "
            f"joint-limit violation {m['joint_limit_violation']:.4f} rad; impedance p2p {m['impedance_err_p2p_late']:.2f} N; "
            f"statuses {r.statuses}"
        )
    print(f"wrote {out}")
    return 0


def write_outputs(sc: Scenario, results: dict[str, RunResult], out: Path, *, mcap: bool = True) -> None:
    """Write ``summary.json``, the PNG plots and (optionally) ``sim.mcap`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "scenario": sc.name,
        "description": sc.description,
        "duration_s": float(next(iter(results.values())).series["t"][-1]) + 0.004 if results else 0.0,
        "targets": {"ee": TARGET.tolist(), "phi": ORIENTATION_TARGET, "joint3": JOINT3_TARGET.tolist()},
        "variants": {
            name: {"metrics": r.metrics, "statuses": r.statuses, "controller": r.controller} for name, r in results.items()
        },
        "thesis": compare_with_thesis(sc, results),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _plots(sc, results, out)
    if mcap:
        _mcap(sc, results, out / "sim.mcap")


def _mcap(sc: Scenario, results: dict[str, RunResult], path: Path) -> None:
    from teleop.common.runtime.mcaplog import McapLog

    meta = {"scenario": {"name": sc.name, "description": sc.description}}
    for name, r in results.items():
        meta[f"variant:{name}"] = {"controller": r.controller, "metrics": json.dumps(r.metrics)}
    with McapLog(path, metadata=meta, flush_interval_s=None) as mlog:
        for name, r in results.items():
            topic = f"/sim/{name}/state"
            mlog.add_topic(topic, _LOGGED)
            s = r.series
            for k in range(len(s["t"])):
                mlog.write(topic, round(s["t"][k] * 1e9), {key: s[key][k] for key in _LOGGED})


def _plots(sc: Scenario, results: dict[str, RunResult], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    first = results[names[0]].series

    fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    for n in names:
        s = results[n].series
        ax[0].plot(s["t"], s["x"][:, 0], label=n)
        ax[1].plot(s["t"], s["x"][:, 1], label=n)
        ax[2].plot(s["t"], s["phi"], label=n)
        ax[3].plot(s["t"], np.linalg.norm(s["j3"] - JOINT3_TARGET, axis=1), label=n)
    for n in names:  # desired dynamics of each run (black dotted)
        s = results[n].series
        ax[0].plot(s["t"], s["x_des"][:, 0], "k:", lw=1)
        ax[1].plot(s["t"], s["x_des"][:, 1], "k:", lw=1)
        ax[2].plot(s["t"], s["phi_des"], "k:", lw=1)
    ax[0].set_ylabel("x [m]")
    ax[1].set_ylabel("y [m]")
    ax[2].set_ylabel("phi [rad]")
    ax[3].set_ylabel("|x2 - target| [m]")
    ax[3].set_xlabel("t [s]")
    ax[0].legend(fontsize=7)
    ax[0].set_title(f"{sc.name}: tasks (black dotted: exact desired dynamics)")
    fig.tight_layout()
    fig.savefig(out / "tasks.png", dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for n in names:
        s = results[n].series
        ax[0].semilogy(s["t"], np.maximum(np.linalg.norm(s["x"] - s["x_des"], axis=1), 1e-6), label=n)
        ax[1].semilogy(s["t"], np.maximum(np.abs(s["phi"] - s["phi_des"]), 1e-6), label=n)
        ax[2].plot(s["t"], np.linalg.norm(s["force"], axis=1), label=n)
    ax[0].set_ylabel("|x - x_d| [m]")
    ax[1].set_ylabel("|phi - phi_d| [rad]")
    ax[2].set_ylabel("|F_ext| [N]")
    ax[2].set_xlabel("t [s]")
    ax[0].legend(fontsize=7)
    ax[0].set_title(f"{sc.name}: errors to the exact desired dynamics")
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=90)
    plt.close(fig)

    nj = first["q"].shape[1]
    for key, fname, unit in (("q", "joints.png", "rad"), ("tau", "torques.png", "N m")):
        fig, ax = plt.subplots(nj, 1, figsize=(8, 2.2 * nj), sharex=True)
        for n in names:
            s = results[n].series
            for j in range(nj):
                ax[j].plot(s["t"], s[key][:, j], label=n)
        for j in range(nj):
            ax[j].set_ylabel(f"{key}{j + 1} [{unit}]")
        ax[-1].set_xlabel("t [s]")
        ax[0].legend(fontsize=7)
        ax[0].set_title(f"{sc.name}: {'joint angles' if key == 'q' else 'applied torques'}")
        fig.tight_layout()
        fig.savefig(out / fname, dpi=90)
        plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for n in names:
        s = results[n].series
        ax[0].plot(s["t"], np.linalg.norm(s["sigma_q"], axis=1), label=n)
        ax[1].plot(s["sigma0"][:, 0], np.gradient(s["sigma0"][:, 0], s["t"]), lw=0.7, label=n)
    ax[0].set_xlabel("t [s]")
    ax[0].set_ylabel("|Sigma_q| [rad/s]")
    ax[1].set_xlabel("Sigma_0,x [N s]")
    ax[1].set_ylabel("dSigma_0,x/dt [N]")
    ax[0].legend(fontsize=7)
    ax[1].set_title("impedance manifold phase plane")
    fig.tight_layout()
    fig.savefig(out / "sliding.png", dpi=90)
    plt.close(fig)
