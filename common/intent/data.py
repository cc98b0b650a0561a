"""Synthetic hand-guiding trajectories for intention estimation (Sec. 6.2.1).

A set holds ``n_direct`` minimum-jerk reaches (6.1) from a uniform random start in the
workspace cube to one of the goals G1..G3 or to a random point (G0), each with
probability 1/4, plus ``n_change`` reaches whose goal changes on the fly (a via point:
at the decision instant a new minimum-jerk motion starts from the current position,
velocity and acceleration). Durations are uniform in ``duration``; a reach to Gi ends at
a point drawn from N(G_i, sigma^2 I); a G0 end point closer than 3 sigma to a goal is
drawn again. Samples are taken at ``rate_hz`` (5 Hz) with Gaussian noise on position
and velocity; the labels are the goal class of each sample, switching at the decision
instant (one-hot goal probabilities).

On disk a set is ``NAME.npz`` (arrays, padded to the longest trajectory, ``label = -1``
past each ``length``) and ``NAME.json`` (the spec, the seed, the goals and one record per
trajectory), readable with numpy and json alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from .minjerk import min_jerk

__all__ = ["DEFAULT_GOALS", "DataSpec", "IntentData", "generate", "generate_pair", "load_data", "FORMAT"]

FORMAT = "teleop.intent.data/1"

#: G1, G2, G3 in the unit workspace cube [m] (G0 is "any other point").
DEFAULT_GOALS: tuple[tuple[float, float, float], ...] = ((0.2, 0.3, 0.25), (0.5, 0.8, 0.45), (0.8, 0.25, 0.65))


@dataclass(frozen=True)
class DataSpec:
    """How a set is generated (Sec. 6.2.1); lengths in [m], times in [s]."""

    n_direct: int = 500  #: point-to-point reaches
    n_change: int = 500  #: reaches with an on-the-fly goal change
    duration: tuple[float, float] = (1.0, 10.0)  #: uniform range of the total duration
    rate_hz: float = 5.0  #: resampling rate (the networks' rate)
    goals: tuple[tuple[float, float, float], ...] = DEFAULT_GOALS
    workspace: tuple[float, float] = (0.0, 1.0)  #: cube [lo, hi]^3
    goal_sigma: float = 0.03  #: spread of the end points around a goal
    noise_pos: float = 0.001  #: std of the position noise
    noise_vel: float = 0.003  #: std of the velocity noise [m/s]
    change_at: tuple[float, float] = (0.3, 0.6)  #: decision instant, fraction of the duration
    first_leg: tuple[float, float] = (0.4, 0.8)  #: fraction of the first reach done at the decision

    def __post_init__(self) -> None:
        if self.n_direct < 0 or self.n_change < 0 or self.n_direct + self.n_change == 0:
            raise ConfigError("n_direct", "need a positive number of trajectories")
        if not 0 < self.duration[0] <= self.duration[1]:
            raise ConfigError("duration", f"need 0 < min <= max, got {self.duration}")
        if self.rate_hz <= 0:
            raise ConfigError("rate_hz", "must be > 0")
        if len(self.goals) < 1 or any(len(g) != 3 for g in self.goals):
            raise ConfigError("goals", "need a list of 3-vectors")
        if not self.workspace[0] < self.workspace[1]:
            raise ConfigError("workspace", "need lo < hi")

    @property
    def n_classes(self) -> int:
        """G0 plus the predefined goals."""
        return 1 + len(self.goals)


@dataclass
class IntentData:
    """A generated set. Arrays are padded to ``T = max(length)`` samples.

    Attributes:
        pos, vel: measured (noisy) position [m] and velocity [m/s], shape (N, T, 3).
        pos_clean, vel_clean: the same without noise (the ideal prediction targets).
        label: goal class per sample (0 = G0, i = Gi), -1 past the end; shape (N, T).
        length: samples per trajectory, shape (N,).
        spec, seed: how it was made; info: one dict per trajectory.
    """

    pos: np.ndarray
    vel: np.ndarray
    pos_clean: np.ndarray
    vel_clean: np.ndarray
    label: np.ndarray
    length: np.ndarray
    spec: DataSpec
    seed: int | list[int]
    info: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.length.size)

    @property
    def goals(self) -> np.ndarray:
        return np.asarray(self.spec.goals, dtype=float)

    @property
    def mask(self) -> np.ndarray:
        """True on real samples, shape (N, T)."""
        return np.arange(self.label.shape[1])[None, :] < self.length[:, None]

    def subset(self, idx: np.ndarray | slice) -> "IntentData":
        idx = np.arange(len(self))[idx]
        T = int(self.length[idx].max())
        return IntentData(
            self.pos[idx, :T], self.vel[idx, :T], self.pos_clean[idx, :T], self.vel_clean[idx, :T],
            self.label[idx, :T], self.length[idx], self.spec, self.seed, [self.info[i] for i in idx],
        )

    def save(self, directory: str | Path, name: str) -> Path:
        """Write ``name.npz`` and ``name.json`` under ``directory``; returns the npz path."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            d / f"{name}.npz", pos=self.pos, vel=self.vel, pos_clean=self.pos_clean,
            vel_clean=self.vel_clean, label=self.label, length=self.length,
        )
        meta = {
            "format": FORMAT, "seed": self.seed, "spec": asdict(self.spec),
            "classes": ["G0"] + [f"G{i + 1}" for i in range(len(self.spec.goals))],
            "arrays": {
                "pos": "measured position [m], (N, T, 3)", "vel": "measured velocity [m/s], (N, T, 3)",
                "pos_clean": "noise-free position", "vel_clean": "noise-free velocity",
                "label": "goal class per sample, -1 = padding, (N, T)", "length": "samples per trajectory, (N,)",
            },
            "trajectories": self.info,
        }
        (d / f"{name}.json").write_text(json.dumps(meta, indent=1))
        return d / f"{name}.npz"


def load_data(path: str | Path) -> IntentData:
    """Read a set written by :meth:`IntentData.save` (``path`` = the npz or the json)."""
    p = Path(path)
    npz, js = p.with_suffix(".npz"), p.with_suffix(".json")
    for f in (npz, js):
        if not f.is_file():
            raise ConfigError("data", f"no such file: {f}")
    meta = json.loads(js.read_text())
    if meta.get("format") != FORMAT:
        raise ConfigError("data", f"{js}: not a {FORMAT} file")
    s = meta["spec"]
    spec = DataSpec(**{k: tuple(map(tuple, v)) if k == "goals" else (tuple(v) if isinstance(v, list) else v) for k, v in s.items()})
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    return IntentData(spec=spec, seed=meta["seed"], info=meta["trajectories"], **arrays)


def _draw_end(rng: np.random.Generator, spec: DataSpec, cls: int) -> np.ndarray:
    lo, hi = spec.workspace
    goals = np.asarray(spec.goals)
    if cls > 0:
        return goals[cls - 1] + rng.normal(0.0, spec.goal_sigma, 3)
    while True:  # G0: anywhere but within 3 sigma of a goal
        p = rng.uniform(lo, hi, 3)
        if np.min(np.linalg.norm(goals - p, axis=1)) > 3 * spec.goal_sigma:
            return p


def _one(rng: np.random.Generator, spec: DataSpec, change: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    lo, hi = spec.workspace
    nc = spec.n_classes
    start = rng.uniform(lo, hi, 3)
    dt = 1.0 / spec.rate_hz
    # The duration on the sampling grid, so that the last sample is the end point.
    T = max(round(float(rng.uniform(*spec.duration)) / dt), 1) * dt
    c1 = int(rng.integers(nc))
    end1 = _draw_end(rng, spec, c1)
    t = np.arange(round(T / dt) + 1) * dt
    info: dict = {"start": start.round(6).tolist(), "duration": round(T, 6), "classes": [c1], "ends": [end1.round(6).tolist()]}
    if not change:
        q = min_jerk(start, end1, T)
        p, v = q.position(t), q.velocity(t)
        lab = np.full(t.size, c1)
    else:
        tc = T * float(rng.uniform(*spec.change_at))
        T1 = tc / float(rng.uniform(*spec.first_leg))
        c2 = int(rng.choice([c for c in range(nc) if c != c1]))
        end2 = _draw_end(rng, spec, c2)
        q1 = min_jerk(start, end1, T1)
        tcv = np.array([tc])
        q2 = min_jerk(q1.position(tcv)[0], end2, T - tc, q1.velocity(tcv)[0], q1.acceleration(tcv)[0])
        before = t < tc
        p = np.where(before[:, None], q1.position(t), q2.position(t - tc))
        v = np.where(before[:, None], q1.velocity(t), q2.velocity(t - tc))
        lab = np.where(before, c1, c2)
        info.update(classes=[c1, c2], ends=info["ends"] + [end2.round(6).tolist()], change_time=round(tc, 6),
                    change_step=int(np.argmax(~before)), first_leg_duration=round(T1, 6))
    return p, v, lab, info


def generate(spec: DataSpec, seed: int | np.random.SeedSequence) -> IntentData:
    """One set, reproducible from ``seed`` (an int or a spawned SeedSequence)."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    rng = np.random.default_rng(ss)
    kinds = [False] * spec.n_direct + [True] * spec.n_change
    rows = [_one(rng, spec, k) for k in kinds]
    N, T = len(rows), max(r[0].shape[0] for r in rows)
    pos_c = np.zeros((N, T, 3))
    vel_c = np.zeros((N, T, 3))
    label = np.full((N, T), -1, dtype=np.int8)
    length = np.array([r[0].shape[0] for r in rows], dtype=np.int32)
    for i, (p, v, lab, _) in enumerate(rows):
        n = p.shape[0]
        pos_c[i, :n], vel_c[i, :n], label[i, :n] = p, v, lab
        pos_c[i, n:], vel_c[i, n:] = p[-1], 0.0
    mask = (np.arange(T)[None, :] < length[:, None])[..., None]
    pos = pos_c + rng.normal(0.0, spec.noise_pos, pos_c.shape) * mask
    vel = vel_c + rng.normal(0.0, spec.noise_vel, vel_c.shape) * mask
    sd = ss.entropy if ss.spawn_key == () else [int(ss.entropy), *map(int, ss.spawn_key)]
    return IntentData(pos, vel, pos_c, vel_c, label, length, spec, sd, [r[3] for r in rows])


def generate_pair(spec: DataSpec, seed: int) -> tuple[IntentData, IntentData]:
    """The training set and an independently seeded validation/test set (Sec. 6.2.1)."""
    a, b = np.random.SeedSequence(int(seed)).spawn(2)
    return generate(spec, a), generate(spec, b)
