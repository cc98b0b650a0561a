"""``teleop tune``: Llewellyn tuning (4.31) and stability certificate (thesis Sec. 4.4-4.5).

Tune::

    teleop tune --round-trip-delay 0.4 --Dm-max 20 --Ms-min 0.2 [--kp 1 --kf 1]
                [--Mm M --Km K --margin 0.8 --Ks-min K] [--out DIR]

solves (4.31) for the worst-case round trip and the device bounds, prints the
tuning and its certificate, and with ``--out`` writes ``summary.json``,
``tuning.toml`` and the plots ``lambda.png`` (Fig. 4.1), ``sensitivity.png``
(Fig. 4.2) and ``transparency.png`` (Fig. 4.3).

Check::

    teleop tune --check FILE.toml [--round-trip-delay S] [--margin M] [--out DIR]

certifies the tuning of FILE — a scenario, or the ``tuning.toml`` snippet below,
which is itself a partial scenario (copy its tables into one) — and says which
condition fails and by how much.

File format (SI units; ``tuning.toml`` is written in it; the tables and keys are the
scenario's, see :mod:`teleop.common.scenario.config`, so absent keys take the scenario
defaults)::

    [impedance]             # desired impedances (4.5), (4.10); one Cartesian axis
    Mm = 0.2                # master mass [kg]                  (required)
    Dm = 20.0               # master damping [N s/m]            (required)
    Km = 0.0                # master stiffness [N/m]            (default 0)
    Ms = 0.2                # slave mass [kg]                   (required)
    Ds = 5.55               # slave damping [N s/m]             (required)
    Ks = 38.5               # slave stiffness [N/m]             (required)
    kp = 1.0                # position scaling [-]              (default 1)
    kf = 1.0                # force scaling [-]                 (default 1)

    [scheme]
    name = "llewellyn"      # must be "llewellyn" for --check
    tau = 0.019             # force-filter constant of (4.27) [s]; 0 = no filter (required)
    round_trip_delay = 0.4  # worst-case d1 + d2 the tuning is made for [s]

The delay checked is ``--round-trip-delay`` when given; else, for a file with
``[channel]`` tables, the larger of ``round_trip_delay`` and the worst case of its
delay models; else ``round_trip_delay`` (then required).

Exit codes: 0 safe (or tuned), 1 ``--check`` found the tuning unsafe, 2 bad input
(one message naming the parameter; nothing is written).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

from teleop.common.analysis.llewellyn import (
    FilterSearch,
    ImpedanceParams,
    StabilityCertificate,
    minimum_filter_constant,
    _check_delay,
    certificate,
)
from teleop.common.analysis.llewellyn_tuning import (
    DEFAULT_MARGIN,
    TuningProblem,
    TuningResult,
    tune,
)
from teleop.common.errors import AnalysisError, ConfigError

__all__ = ["add_arguments", "run", "load_tuning_toml", "tuning_toml_text"]

#: parameter name (as in AnalysisError.parameter) -> command-line option
_OPTIONS = {
    "round_trip_delay": "--round-trip-delay", "kp": "--kp", "kf": "--kf", "Mm": "--Mm",
    "Km": "--Km", "Dm_max": "--Dm-max", "Ms_min": "--Ms-min", "margin": "--margin",
    "Ks_min": "--Ks-min", "sensitivity": "--sensitivity",
}

_STATION_KEYS: tuple[tuple[str, str], ...] = (
    ("Mm", "master mass [kg]"), ("Dm", "master damping [N s/m]"),
    ("Km", "master stiffness [N/m]"), ("Ms", "slave mass [kg]"),
    ("Ds", "slave damping [N s/m]"), ("Ks", "slave stiffness [N/m]"),
    ("kp", "position scaling [-]"), ("kf", "force scaling [-]"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``teleop tune``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "File format of --check and tuning.toml: see `python -m pydoc teleop.tune`."
    parser.add_argument("--check", metavar="FILE.toml",
                        help="certify the tuning in FILE instead of tuning")
    parser.add_argument("--small-gain", metavar="SCENARIO.toml",
                        help="chapter 2: the small-gain condition (2.29)-(2.32) of a scenario's two-stage "
                             "teleoperator on a rigid fixture (exit 1 if it fails)")
    parser.add_argument("--round-trip-delay", type=float, metavar="S",
                        help="worst-case round-trip delay d1 + d2 [s] (required to tune)")
    parser.add_argument("--kp", type=float, default=1.0, help="position scaling k_p [-] (1)")
    parser.add_argument("--kf", type=float, default=1.0, help="force scaling k_f [-] (1)")
    parser.add_argument("--Mm", type=float, metavar="KG",
                        help="master mass [kg]; no effect on stability (default: --Ms-min)")
    parser.add_argument("--Km", type=float, default=0.0, metavar="N/M",
                        help="master stiffness [N/m] (0)")
    parser.add_argument("--Dm-max", type=float, metavar="NS/M",
                        help="largest master damping (4.31b) [N s/m] (required to tune)")
    parser.add_argument("--Ms-min", type=float, metavar="KG",
                        help="smallest slave mass (4.31c) [kg] (required to tune)")
    parser.add_argument("--margin", type=float, metavar="M",
                        help=f"Ks <= M K_c,tau for the '<<' of (4.31e) (tune: {DEFAULT_MARGIN}; "
                             "check: 1, the bare (4.29))")
    parser.add_argument("--Ks-min", type=float, default=0.0, metavar="N/M",
                        help="smallest acceptable slave stiffness [N/m] (0: none)")
    parser.add_argument("--sensitivity", type=float, default=30.0, metavar="PCT",
                        help="+- percent variation in sensitivity.png (30)")
    parser.add_argument("--seed", type=int, default=0, help="optimiser seed (0)")
    parser.add_argument("--out", metavar="DIR", help="write summary.json, tuning.toml, PNGs here")


# ------------------------------------------------------------------ TOML in/out


def load_tuning_toml(
    path: str | Path, round_trip_delay: float | None = None
) -> tuple[ImpedanceParams, float]:
    """Read the tuning of a scenario or ``tuning.toml`` file (module docstring).

    Args:
        path: the TOML file.
        round_trip_delay: the delay to check against [s]; None: from the file.

    Returns:
        ``(params, round_trip_delay)``.

    Raises:
        AnalysisError: unreadable file (``"file"``), an invalid key (its dotted name,
            e.g. ``"impedance.Ds"``), or a scheme other than llewellyn.
    """
    from teleop.channel.delay import max_delay
    from teleop.common.errors import ConfigError
    from teleop.common.runtime.scenario import load_scenario

    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise AnalysisError("file", f"cannot read {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise AnalysisError("file", f"{path} is not valid TOML: {exc}") from None
    scheme = doc.get("scheme", {})
    if not isinstance(scheme, dict) or scheme.get("name") != "llewellyn":
        name = scheme.get("name") if isinstance(scheme, dict) else scheme
        raise AnalysisError("scheme.name", f"--check certifies the 'llewellyn' scheme, got {name!r}")
    try:
        sc = load_scenario(path, ["scenario.allow_unstable=true"])
    except ConfigError as exc:
        raise AnalysisError(exc.key, str(exc).split(": ", 1)[-1]) from None
    from teleop.channel.schemes import make_scheme
    from teleop.channel.schemes.llewellyn import impedance_params

    params = impedance_params(sc, make_scheme(sc).tau)  # type: ignore[attr-defined]
    if round_trip_delay is not None:
        key, value = "round_trip_delay", round_trip_delay
    else:
        declared = scheme.get("round_trip_delay")
        if "channel" in doc:
            channel = max_delay(sc, "master_to_slave") + max_delay(sc, "slave_to_master")
            key, value = "scheme.round_trip_delay", max(channel, float(declared or 0.0))
        elif declared is None:
            raise AnalysisError("scheme.round_trip_delay",
                                "missing (worst-case round trip [s]); or pass --round-trip-delay")
        else:
            key, value = "scheme.round_trip_delay", declared
    try:
        delay = _check_delay(value)
    except AnalysisError as exc:
        raise AnalysisError(key, str(exc).split(": ", 1)[1]) from None
    return params, delay


def tuning_toml_text(params: ImpedanceParams, round_trip_delay: float, header: str = "") -> str:
    """The ``tuning.toml`` snippet (format in this module's docstring); floats round-trip."""
    lines = ["# Llewellyn tuning, thesis Sec. 4.4 (SI units). Check: teleop tune --check FILE"]
    lines += [f"# {h}" for h in header.splitlines() if h]
    lines += ["", "[impedance]  # desired impedances (4.5) master, (4.10) slave; one axis"]
    for key, comment in _STATION_KEYS:
        lines.append(f"{key} = {float(getattr(params, key))!r}  # {comment}")
    lines += [
        "",
        "[scheme]",
        'name = "llewellyn"',
        f"tau = {params.tau!r}  # force-feedback filter 1/(1 + s tau)^2, (4.27) [s]",
        f"round_trip_delay = {float(round_trip_delay)!r}  # worst-case d1 + d2 certified [s]",
        "",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------------ run


def _fmt_params(p: ImpedanceParams) -> str:
    return (f"  Mm = {p.Mm:.6g} kg, Dm = {p.Dm:.6g} N s/m, Km = {p.Km:.6g} N/m\n"
            f"  Ms = {p.Ms:.6g} kg, Ds = {p.Ds:.6g} N s/m, Ks = {p.Ks:.6g} N/m\n"
            f"  kp = {p.kp:.6g}, kf = {p.kf:.6g}, tau = {p.tau:.6g} s")


def _describe_tuning(res: TuningResult) -> str:
    pb = res.problem
    return (
        f"Tuning (4.31) for a {pb.round_trip_delay:g} s worst-case round trip: "
        f"Dm <= {pb.Dm_max:g}, Ms >= {pb.Ms_min:g}, Ks <= {pb.margin:g} K_c,tau"
        + (f", Ks >= {pb.Ks_min:g}" if pb.Ks_min > 0 else "") + "\n"
        + _fmt_params(res.params) + " (= tau_c, (4.31f))\n"
        f"  w_0 = {res.omega_0:.6g} rad/s (maximised); Ks/K_c,tau = {res.stiffness_ratio:.4g}; "
        f"active: {', '.join(res.active) or 'none'}"
    )


def _describe_search(params: ImpedanceParams, d: float, margin: float) -> tuple[str, dict[str, Any]]:
    """tau_c of (4.30) and tau_min (the smallest certified tau) side by side."""
    fs: FilterSearch = minimum_filter_constant(params, d, margin=margin)
    tmin = "none" if fs.tau_min is None else f"{fs.tau_min:.6g} s ({fs.tau_min / fs.tau_c:.4g} tau_c)"
    line = (f"filter: tau_c = {fs.tau_c:.6g} s (4.30)   tau_min = {tmin} (certified, "
            f"d_rt = {d:g} s)   tau = {params.tau:.6g} s\n  {fs.reason}")
    return line, {"tau_c": fs.tau_c, "tau_min": fs.tau_min,
                  "tau_max": fs.tau_max if math.isfinite(fs.tau_max) else None, "reason": fs.reason}


def _figures(params: ImpedanceParams, d: float, percent: float) -> dict[str, Any]:
    from teleop.tune import plots as tune_plots

    return {
        "lambda.png": tune_plots.lambda_figure(params, d),
        "sensitivity.png": tune_plots.sensitivity_figure(params, d, percent),
        "transparency.png": tune_plots.transparency_figure(params, d),
    }


def _write(out: Path, texts: dict[str, str], figures: dict[str, Any]) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():
        (out / name).write_text(text)
    for name, fig in figures.items():
        fig.savefig(out / name, dpi=120)
    return sorted([*texts, *figures])


def _json(data: dict[str, Any]) -> str:
    return json.dumps(data, indent=2, allow_nan=False) + "\n"


def _run_tune(args: argparse.Namespace) -> int:
    if args.round_trip_delay is None:
        raise AnalysisError("round_trip_delay", "required to tune (worst-case d1 + d2 [s])")
    for name in ("Dm_max", "Ms_min"):
        if getattr(args, name) is None:
            raise AnalysisError(name, f"required to tune ({_OPTIONS[name]})")
    problem = TuningProblem(
        round_trip_delay=args.round_trip_delay, Dm_max=args.Dm_max, Ms_min=args.Ms_min,
        kp=args.kp, kf=args.kf, Mm=args.Mm, Km=args.Km,
        margin=DEFAULT_MARGIN if args.margin is None else args.margin,
        Ks_min=args.Ks_min, seed=args.seed,
    )
    _check_percent(args.sensitivity)
    res = tune(problem)
    cert = res.certificate
    print(_describe_tuning(res))
    print(cert.describe())
    search_line, search = _describe_search(res.params, problem.round_trip_delay, 1.0)
    print(search_line)
    if args.out:
        d = problem.round_trip_delay
        figures = _figures(res.params, d, args.sensitivity)
        header = (f"from: teleop tune --round-trip-delay {d:g} --Dm-max {problem.Dm_max:g} "
                  f"--Ms-min {problem.Ms_min:g} --kp {problem.kp:g} --kf {problem.kf:g} "
                  f"--margin {problem.margin:g}\nw_0 = {res.omega_0:.6g} rad/s, certificate: "
                  f"{'SAFE' if cert.ok else 'UNSAFE'}")
        summary = {
            "command": "tune",
            "problem": {k: getattr(problem, k) for k in (
                "round_trip_delay", "Dm_max", "Ms_min", "kp", "kf", "Mm", "Km", "margin",
                "Ks_min", "seed")},
            "tuning": res.to_dict(),
            "certificate": cert.to_dict(),
            "filter": search,
        }
        files = _write_all(Path(args.out), summary, {"tuning.toml": tuning_toml_text(
            res.params, d, header)}, figures)
        print(f"wrote {', '.join(files)} to {args.out}")
    return 0 if cert.ok else 1


def _run_check(args: argparse.Namespace) -> int:
    params, d = load_tuning_toml(args.check, args.round_trip_delay)
    _check_percent(args.sensitivity)
    cert: StabilityCertificate = certificate(params, d, margin=1.0 if args.margin is None
                                             else args.margin)
    print(f"{args.check}:\n" + _fmt_params(params))
    print(cert.describe())
    search_line, search = _describe_search(params, d, 1.0 if args.margin is None else args.margin)
    print(search_line)
    if args.out:
        summary = {"command": "check", "file": str(args.check), "certificate": cert.to_dict(),
                   "filter": search}
        files = _write_all(Path(args.out), summary, {}, _figures(params, d, args.sensitivity))
        print(f"wrote {', '.join(files)} to {args.out}")
    return 0 if cert.ok else 1


def _write_all(out: Path, summary: dict[str, Any], texts: dict[str, str],
               figures: dict[str, Any]) -> list[str]:
    names = sorted(["summary.json", *texts, *figures])
    summary = {**summary, "files": names}
    return _write(out, {"summary.json": _json(summary), **texts}, figures)


def _check_percent(percent: float) -> None:
    if not (math.isfinite(percent) and 0.0 < percent < 100.0):
        raise AnalysisError("sensitivity", f"sensitivity variation must be in (0, 100) %, got {percent}")


def _run_small_gain(args: argparse.Namespace) -> int:
    from teleop.common.analysis.small_gain import TeleoperatorModel, small_gain_margin
    from teleop.common.runtime.scenario import load_scenario

    model = TeleoperatorModel.from_scenario(load_scenario(args.small_gain))
    r = small_gain_margin(model)
    g = model.kp * model.kf
    print(f"{args.small_gain}: Z_m = {model.Mm:g} s + {model.Dm:g}, Z_h = {model.Mh:g} s + {model.Dh:g} + "
          f"{model.Kh:g}/s, k_p k_f C = {g * model.Ds:g} + {g * model.Ks:g}/s")
    print(f"  (2.29) |C| < |Z_h + Z_m| for all w: {'holds' if r.satisfied else 'FAILS'} "
          f"(min ratio {r.margin:.3f} at {r.omega_worst:.3g} rad/s)")
    print(f"  (2.31) K < K_h: {r.low_frequency};  (2.32) D < D_m + D_h: {r.damping_rule}")
    if args.out:
        summary = {"command": "small-gain", "file": str(args.small_gain), "satisfied": r.satisfied,
                   "margin": r.margin, "omega_worst": r.omega_worst, "low_frequency": r.low_frequency,
                   "damping_rule": r.damping_rule}
        files = _write_all(Path(args.out), summary, {}, {})
        print(f"wrote {', '.join(files)} to {args.out}")
    return 0 if r.satisfied else 1


def run(args: argparse.Namespace) -> int:
    """Run ``teleop tune``; returns the exit code (0 ok, 1 unsafe, 2 bad input)."""
    try:
        if getattr(args, "small_gain", None):
            return _run_small_gain(args)
        if args.check:
            return _run_check(args)
        return _run_tune(args)
    except ConfigError as exc:
        print(f"teleop tune: error: {exc}", file=sys.stderr)
        return 2
    except AnalysisError as exc:
        option = _OPTIONS.get(exc.parameter)
        hint = f" (option {option})" if option else ""
        print(f"teleop tune: error: {exc}{hint}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"teleop tune: error: cannot write to {args.out}: {exc}", file=sys.stderr)
        return 2
