"""The Sec. 6.4 experiment: simulated subjects guide the arm through the goals with and
without assistance; energy per unit path length, Wilcoxon signed-rank test and the 95 %
confidence interval of the mean reduction (Fig. 6.13), plus Figs. 6.10-6.12.

Scenario keys: see ``deploy/scenarios/sec6_4_assist.toml`` (tables ``[assist]`` and
``[experiment]``); unknown keys and bad values raise :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from teleop.common.errors import ConfigError
from teleop.common.intent.assist import Admittance, Assistance, WorkspaceMap
from teleop.common.intent.data import DEFAULT_GOALS
from teleop.common.intent.worker import InferenceWorker
from teleop.common.stations.hands_on import AssistedLoop, HandsOnArm, Segment, SimulatedHuman

__all__ = ["AssistConfig", "ExperimentConfig", "is_assist_scenario", "load_assist_scenario", "make_subjects",
           "run_subject", "run_experiment", "assistance_summary", "save_first", "load_first", "assist_config_of", "CLOCKS",
           "FIRST_LOGS"]

#: how a run is clocked: ``lockstep`` (as fast as it computes, each estimate used exactly
#: ``latency`` ticks after its sample: reproducible) or ``realtime`` (every Ts tick paced
#: to the wall clock, the networks' newest finished estimate used, never waited for)
CLOCKS = ("lockstep", "realtime")
#: subject 0's two runs with their per-tick logs, beside ``summary.json`` (for ``teleop plot``)
FIRST_LOGS = "subject0_logs.npz"

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "sec6_4_assist.toml"


@dataclass(frozen=True)
class AssistConfig:
    period: float = 0.004
    substep: float = 0.001
    mass: float = 10.0
    damping: float = 50.0
    threshold: float = 0.6
    slope: float = 3.0
    network_rate: float = 5.0
    latency: int = 10
    classifier: str = "lstm"
    models: str = ""
    force_noise: float = 0.3
    workspace_origin: tuple[float, float, float] = (0.25, -0.25, 0.2)
    workspace_size: float = 0.5

    @property
    def rate_ticks(self) -> int:
        return round(1.0 / (self.network_rate * self.period))


@dataclass(frozen=True)
class ExperimentConfig:
    subjects: int = 14
    seed: int = 1
    sequence: tuple[str, ...] = ("G1", "N1", "G2", "N2", "G3", "N3", "G1>G2")
    null_points: tuple[tuple[float, float, float], ...] = ((0.45, 0.5, 0.6), (0.3, 0.65, 0.5), (0.6, 0.55, 0.35))
    grip_stiffness: tuple[float, float] = (200.0, 600.0)
    grip_damping: tuple[float, float] = (10.0, 30.0)
    speed: tuple[float, float] = (0.12, 0.25)
    dwell: float = 1.0
    switch: float = 0.5


def _typed(cls, table: dict[str, Any], key: str):
    known = {f.name: f for f in fields(cls)}
    kw = {}
    for k, v in table.items():
        if k not in known:
            raise ConfigError(f"{key}.{k}", f"unknown key; known: {sorted(known)}")
        d = getattr(cls(), k)
        try:
            if isinstance(d, bool) or isinstance(d, str):
                if not isinstance(v, type(d)):
                    raise TypeError
                kw[k] = v
            elif isinstance(d, int):
                if not isinstance(v, int) or isinstance(v, bool):
                    raise TypeError
                kw[k] = v
            elif isinstance(d, float):
                kw[k] = float(v)
            elif isinstance(d, tuple) and d and isinstance(d[0], tuple):
                kw[k] = tuple(tuple(float(c) for c in p) for p in v)
                if any(len(p) != 3 for p in kw[k]):
                    raise TypeError
            elif isinstance(d, tuple) and d and isinstance(d[0], str):
                kw[k] = tuple(str(s) for s in v)
            else:
                kw[k] = tuple(float(c) for c in v)
                if len(kw[k]) != len(d):
                    raise TypeError
        except (TypeError, ValueError):
            raise ConfigError(f"{key}.{k}", f"expected a value like {d!r}, got {v!r}") from None
    return cls(**kw)


def _check(a: AssistConfig, e: ExperimentConfig) -> None:
    for k in ("period", "substep", "mass", "damping", "slope", "network_rate", "workspace_size"):
        if not getattr(a, k) > 0:
            raise ConfigError(f"assist.{k}", f"must be > 0, got {getattr(a, k)}")
    if not 0 < a.threshold <= 1:
        raise ConfigError("assist.threshold", "must be in (0, 1]")
    if abs(a.rate_ticks * a.network_rate * a.period - 1.0) > 1e-9:
        raise ConfigError("assist.network_rate", "1 / (network_rate * period) must be a whole number of ticks")
    if a.classifier not in ("lstm", "srn"):
        raise ConfigError("assist.classifier", f"must be 'lstm' or 'srn', got {a.classifier!r}")
    if a.latency < 0 or a.latency >= a.rate_ticks:
        raise ConfigError("assist.latency", f"must be in [0, {a.rate_ticks})")
    if e.subjects < 1:
        raise ConfigError("experiment.subjects", "must be >= 1")
    for k in ("grip_stiffness", "grip_damping", "speed"):
        lo, hi = getattr(e, k)
        if not 0 < lo <= hi:
            raise ConfigError(f"experiment.{k}", f"need 0 < low <= high, got {[lo, hi]}")
    for i, s in enumerate(e.sequence):
        for part in s.split(">"):
            _target(part, e, f"experiment.sequence[{i}]")


def _target(name: str, e: ExperimentConfig, key: str) -> tuple[np.ndarray, int]:
    """Target in the networks' cube and its goal class."""
    if len(name) >= 2 and name[0] == "G" and name[1:].isdigit() and 1 <= int(name[1:]) <= len(DEFAULT_GOALS):
        return np.array(DEFAULT_GOALS[int(name[1:]) - 1]), int(name[1:])
    if len(name) >= 2 and name[0] == "N" and name[1:].isdigit() and 1 <= int(name[1:]) <= len(e.null_points):
        return np.array(e.null_points[int(name[1:]) - 1]), 0
    raise ConfigError(key, f"unknown target {name!r}: G1..G{len(DEFAULT_GOALS)} or N1..N{len(e.null_points)}")


def is_assist_scenario(path: str | Path | None) -> bool:
    """Whether the TOML file is a hands-on experiment (tables ``[assist]``/``[experiment]``,
    no teleoperation ``[scenario]``), so that ``teleop demo -s FILE`` runs it here."""
    if path is None or not Path(path).is_file():
        return False
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
        return False  # the teleoperation loader reports it, naming the file
    return bool({"assist", "experiment"} & set(doc)) and "scenario" not in doc


def load_assist_scenario(path: str | Path | None, overrides: list[str] = ()) -> tuple[AssistConfig, ExperimentConfig]:
    p = DEFAULT_SCENARIO if path is None else Path(path)
    if not p.is_file():
        raise ConfigError("scenario", f"no such file: {p}")
    doc = tomllib.loads(p.read_text())
    for o in overrides:
        if "=" not in o:
            raise ConfigError("--set", f"expected KEY=VALUE, got {o!r}")
        k, v = o.split("=", 1)
        parts = k.strip().split(".")
        if len(parts) != 2:
            raise ConfigError(k, "expected TABLE.KEY")
        try:
            val = tomllib.loads(f"v = {v}")["v"]
        except tomllib.TOMLDecodeError:
            val = v
        doc.setdefault(parts[0], {})[parts[1]] = val
    for k in doc:
        if k not in ("assist", "experiment"):
            raise ConfigError(k, "unknown table; known: assist, experiment")
    a = _typed(AssistConfig, doc.get("assist", {}), "assist")
    e = _typed(ExperimentConfig, doc.get("experiment", {}), "experiment")
    _check(a, e)
    return a, e


@dataclass
class Subject:
    index: int
    stiffness: float
    damping: float
    speed: float


def make_subjects(e: ExperimentConfig) -> list[Subject]:
    rng = np.random.default_rng(e.seed)
    return [Subject(i, float(rng.uniform(*e.grip_stiffness)), float(rng.uniform(*e.grip_damping)),
                    float(rng.uniform(*e.speed))) for i in range(e.subjects)]


def _segments(e: ExperimentConfig, wmap: WorkspaceMap) -> list[Segment]:
    segs = []
    for i, s in enumerate(e.sequence):
        parts = s.split(">")
        t1, c1 = _target(parts[0], e, f"experiment.sequence[{i}]")
        seg = Segment(wmap.to_robot(t1), c1, switch=e.switch)
        if len(parts) > 1:
            t2, c2 = _target(parts[1], e, f"experiment.sequence[{i}]")
            seg.then, seg.then_label = wmap.to_robot(t2), c2
        segs.append(seg)
    return segs


@dataclass
class RunResult:
    assisted: bool
    energy: float  #: positive work of the human [J]
    path: float  #: path length [m]
    duration: float
    log: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    samples: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  #: 5 Hz ticks
    segment_starts: list[int] = field(default_factory=list)
    final_error: float = 0.0
    clock: str = "lockstep"
    deadline_misses: int = 0  #: realtime: ticks that ended later than one period past their slot
    worst_lateness: float = 0.0  #: realtime: latest end of a tick past its slot [s]

    @property
    def energy_per_length(self) -> float:
        return self.energy / max(self.path, 1e-9)


def run_subject(a: AssistConfig, e: ExperimentConfig, subject: Subject, assisted: bool, models: dict,
                max_time: float = 200.0, keep_log: bool = False, clock: str = "lockstep") -> RunResult:
    """One subject's pass through the sequence, with or without the assistance.

    ``clock``: one of :data:`CLOCKS`. The networks run on their own thread either way;
    in real time the loop ticks every Ts of wall time and uses the newest estimate.
    """
    if clock not in CLOCKS:
        raise ConfigError("clock", f"must be one of {CLOCKS}, got {clock!r}")
    from teleop.common.intent.models import IntentEstimator

    wmap = WorkspaceMap(np.array(a.workspace_origin), a.workspace_size)
    human_box: list[SimulatedHuman] = []
    arm = HandsOnArm(a.period, lambda t, x, v: human_box[0].force(t, x, v), substep=a.substep,
                     force_noise=a.force_noise, seed=e.seed * 1000 + subject.index)
    human = SimulatedHuman(_segments(e, wmap), arm.p0, subject.stiffness, subject.damping,
                           lambda d: max(1.0, d / subject.speed), dwell=e.dwell)
    human_box.append(human)
    est = IntentEstimator(models["predictor"], models[a.classifier])
    realtime = clock == "realtime"
    worker = InferenceWorker(est, lockstep=not realtime, latency=a.latency)
    goals = np.array([wmap.to_robot(g) for g in DEFAULT_GOALS])
    assist = Assistance(goals, a.threshold, a.slope) if assisted else None
    loop = AssistedLoop(arm, human, Admittance(a.mass, a.damping, a.period), assist, worker, wmap,
                        rate_ticks=a.rate_ticks)
    misses, worst = 0, 0.0
    try:
        n_max = int(max_time / a.period)
        t0 = time.perf_counter()
        while not human.done and loop.tick < n_max:
            loop.step()
            if realtime:  # pace the tick to its slot on the wall clock
                late = time.perf_counter() - (t0 + loop.tick * a.period)
                worst = max(worst, late)
                if late > a.period:
                    misses += 1
                elif late < 0.0:
                    time.sleep(-late)
    finally:
        worker.close()
    log = loop.log.arrays()
    power = log["power"]
    energy = float(np.sum(np.clip(power, 0.0, None)) * a.period)
    path = float(np.sum(np.linalg.norm(log["xd"], axis=1)) * a.period)
    last = human.segments[-1]
    final = last.then if last.then is not None else last.target
    res = RunResult(assisted, energy, path, float(log["t"][-1]), segment_starts=loop.segment_starts,
                    final_error=float(np.linalg.norm(log["x"][-1] - final)), clock=clock,
                    deadline_misses=misses, worst_lateness=max(0.0, worst))
    if keep_log:
        res.log = log
        res.samples = np.arange(0, loop.tick, a.rate_ticks)
    return res


def assistance_summary(without: np.ndarray, with_: np.ndarray) -> dict:
    """Reduction of the energy per unit length: per subject, Wilcoxon p, ci95 of the mean [%]."""
    from scipy import stats

    red = 100.0 * (1.0 - with_ / without)
    n = red.size
    mean = float(red.mean())
    if n > 1:
        half = float(stats.t.ppf(0.975, n - 1) * red.std(ddof=1) / math.sqrt(n))
        p = float(stats.wilcoxon(without, with_).pvalue)
    else:
        half, p = None, None  # undefined for one subject (JSON null)
    ci = [round(mean - half, 3), round(mean + half, 3)] if half is not None else [None, None]
    return {"reduction_percent": np.round(red, 3).tolist(), "mean_reduction_percent": round(mean, 3),
            "ci95": ci, "wilcoxon_p": p, "subjects": n,
            "thesis": {"ci95": [9.3, 15.3], "wilcoxon_p": 1.2e-4, "subjects": 14}}


def save_first(first: tuple[RunResult, RunResult], path: str | Path) -> Path:
    """Subject 0's runs without and with assistance, per-tick logs included, as one npz."""
    arrays: dict[str, np.ndarray] = {}
    for tag, r in zip(("without", "with"), first):
        arrays.update({f"{tag}.log.{k}": v for k, v in r.log.items()})
        arrays[f"{tag}.samples"] = np.asarray(r.samples, dtype=int)
        arrays[f"{tag}.segment_starts"] = np.asarray(r.segment_starts, dtype=int)
        arrays[f"{tag}.scalars"] = np.array([r.energy, r.path, r.duration, r.final_error])
    np.savez_compressed(path, **arrays)
    return Path(path)


def load_first(path: str | Path) -> tuple[RunResult, RunResult]:
    """What :func:`save_first` wrote, as the two :class:`RunResult` (for the figures)."""
    with np.load(path) as z:
        runs = []
        for tag in ("without", "with"):
            e, p, d, f = (float(v) for v in z[f"{tag}.scalars"])
            log = {k.split(".", 2)[2]: z[k] for k in z.files if k.startswith(f"{tag}.log.")}
            runs.append(RunResult(tag == "with", e, p, d, log=log, samples=z[f"{tag}.samples"],
                                  segment_starts=[int(i) for i in z[f"{tag}.segment_starts"]], final_error=f))
    return runs[0], runs[1]


def assist_config_of(summary: dict) -> AssistConfig:
    """The :class:`AssistConfig` a ``summary.json`` recorded (``summary["assist"]``)."""
    d = dict(summary["assist"])
    d["workspace_origin"] = tuple(d["workspace_origin"])
    return AssistConfig(**d)


def run_experiment(scenario: str | Path | None, overrides: list[str], out: str | Path, *, subjects: int | None = None,
                   models: str | Path | None = None, log=print, plot=None, clock: str = "lockstep") -> dict:
    """``teleop intent assist`` and ``teleop demo -s sec6_4_assist.toml``: every subject
    with and without assistance; writes summary.json and subject 0's logs (:func:`save_first`).

    ``plot(first, rows, summary, assist_config, beta, out) -> [paths]`` draws the figures
    (``first``: subject 0's two runs with their logs). ``clock``: one of :data:`CLOCKS`.
    Returns the summary.
    """
    if clock not in CLOCKS:
        raise ConfigError("--clock", f"must be one of {CLOCKS}, got {clock!r}")
    subjects_n = subjects
    a, e = load_assist_scenario(scenario, list(overrides))
    if subjects_n is not None:
        if subjects_n < 1:
            raise ConfigError("--subjects", "must be >= 1")
        e = replace(e, subjects=subjects_n)
    from teleop.common.intent.models import load_models

    mdir = models if models is not None else (a.models or None)
    nets = load_models(mdir)
    if a.classifier not in nets:
        raise ConfigError("assist.classifier", f"no {a.classifier} model in {mdir or 'the shipped models'}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, first = [], None
    for s in make_subjects(e):
        r0 = run_subject(a, e, s, False, nets, keep_log=s.index == 0, clock=clock)
        r1 = run_subject(a, e, s, True, nets, keep_log=s.index == 0, clock=clock)
        if s.index == 0:
            first = (r0, r1)
        rows.append({"subject": s.index, "grip_stiffness": round(s.stiffness, 2), "grip_damping": round(s.damping, 2),
                     "speed": round(s.speed, 3),
                     "without": {"energy": r0.energy, "path": r0.path, "energy_per_length": r0.energy_per_length,
                                 "duration": r0.duration, "final_error": r0.final_error},
                     "with": {"energy": r1.energy, "path": r1.path, "energy_per_length": r1.energy_per_length,
                              "duration": r1.duration, "final_error": r1.final_error}})
        if clock == "realtime":
            for tag, r in (("without", r0), ("with", r1)):
                rows[-1][tag].update(deadline_misses=r.deadline_misses, worst_lateness_s=round(r.worst_lateness, 4))
        log(f"subject {s.index:2d} (K_g {s.stiffness:5.0f}, D_g {s.damping:4.1f}, {s.speed:.2f} m/s): "
            f"{r0.energy_per_length:6.2f} -> {r1.energy_per_length:6.2f} J/m "
            f"({100 * (1 - r1.energy_per_length / r0.energy_per_length):+.1f} %)")
    w0 = np.array([r["without"]["energy_per_length"] for r in rows])
    w1 = np.array([r["with"]["energy_per_length"] for r in rows])
    summ = assistance_summary(w0, w1)
    summ["per_subject"] = rows
    summ["energy_per_length_unit"] = "J/m (positive work of the human force over the TCP path length)"
    bayes_file = Path(mdir) / "bayes.json" if mdir else None
    from teleop.common.intent.models import SHIPPED

    bayes_file = bayes_file if bayes_file and bayes_file.is_file() else SHIPPED / "bayes.json"
    beta = json.loads(bayes_file.read_text())["beta"] if bayes_file.is_file() else None
    summary = {"scenario": str(scenario or DEFAULT_SCENARIO), "clock": clock, "assist": {f.name: getattr(a, f.name) for f in fields(a)},
               "experiment": {f.name: getattr(e, f.name) for f in fields(e)}, "assistance": summ,
               "bayes_beta": beta, "seconds": round(time.perf_counter() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    save_first(first, out / FIRST_LOGS)
    paths = plot(first, rows, summ, a, beta, out) if plot is not None else []
    ci, pw = summ["ci95"], summ["wilcoxon_p"]
    log(f"energy per unit length reduction: mean {summ['mean_reduction_percent']:.1f} %, ci95 "
        + ("n/a" if ci[0] is None else f"[{ci[0]:.1f}, {ci[1]:.1f}] %")
        + ", Wilcoxon p = " + ("n/a" if pw is None else f"{pw:.2g}") + " "
        f"over {summ['subjects']} subjects (thesis: [9.3, 15.3] %, p = 1.2e-4, 14 subjects)")
    log(f"wrote {out}/summary.json, {FIRST_LOGS}" + "".join(f", {p.name}" for p in paths))
    return summary
