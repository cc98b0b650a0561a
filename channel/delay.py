"""Per-direction one-way delay models injected by the channel.

The channel asks its direction's model, once per received packet, how long that
packet stays in flight: ``d = model.delay(seq, t_send)`` [s], and delivers it at
``t_send + d``. Models are picked by name from :data:`DELAY_MODELS` with
:func:`make_delay_model`, from a TOML table such as::

    [channel.master_to_slave.delay]
    kind = "variable"     # constant | variable | jitter | trace
    d_min = 0.02          # [s]
    d_max = 0.2           # [s]
    rate = 0.5            # max |d'(t)| [s/s], < 1 so packets keep their order

Keys of each kind (defaults in brackets, times in [s]):

- ``constant``: ``d`` (required, >= 0).
- ``variable``: the thesis's "variable communication delay between 20 ms and 200 ms"
  each way (Sec. 4.6), a time-varying d(t) in ``[d_min, d_max]`` (both required,
  ``0 <= d_min <= d_max``) with ``|d'(t)| <= rate`` [0.5], ``0 < rate < 1``;
  ``profile`` ["random_walk"] or "sine".

  * ``random_walk``: piecewise linear. From its current level the walk heads for a
    target level drawn uniform in ``[d_min, d_max]`` at a slope drawn uniform in
    ``[min_rate, rate]`` (``min_rate`` [rate / 4], ``0 < min_rate <= rate``), then
    holds that level for a time drawn uniform in ``[0, hold_max]`` [0] and draws the
    next target. Targets span the whole range, so the walk sweeps it in a few
    seconds instead of hovering (with the thesis's 20-200 ms and rate 0.5 a segment
    lasts about 0.2 s). Time is cut into independent epochs of
    ``max(10 s, 4 (d_max - d_min) / rate)``; each epoch starts and ends at a
    seeded boundary level and is generated from its own seed, so a delay at any
    ``t_send`` costs the same whatever the clock's origin, and memory stays bounded.
    The last segment of an epoch heads for the next boundary at the slope that
    reaches it on time (never above ``rate``).
  * ``sine``: ``d = mid + amp sin(2 pi t / period + phase)`` with
    ``mid = (d_min + d_max) / 2``, ``amp = (d_max - d_min) / 2``; ``period``
    (required, > 0) and ``phase`` [0.0] [rad]; requires ``2 pi amp / period <= rate``.

  d(t) is evaluated at ``t_send``; ``t_send < 0`` gives d(0). Since
  ``d/dt (t + d(t)) >= 1 - rate > 0`` delivery times strictly increase with the
  send time: packets never overtake, and the receiver's newest-wins policy keeps the
  whole delay (issue 2: independent per-packet delays would shrink it towards d_min).
- ``jitter``: ``d = base + X`` with X >= 0 drawn independently per packet, so packets
  may overtake each other. ``base`` [0.0] >= 0, ``distribution`` ["uniform"]:
  ``"uniform"`` on ``[0, spread]`` (``spread`` required, >= 0) or
  ``"exponential"`` with scale ``mean`` (required, > 0) truncated at ``max``
  (required, > 0, may be ``inf``): X has density proportional to
  ``exp(-x / mean)`` on ``[0, max]``, so its actual mean is
  ``mean - max e^(-max/mean) / (1 - e^(-max/mean))``, below ``mean``.
- ``trace``: a CSV file ``path`` (required; relative to the scenario's directory) of
  ``t,delay`` rows in [s]: an optional header line, ``#`` comments and blank lines
  allowed, ``t`` strictly increasing, delays >= 0. Linear interpolation in ``t``,
  held beyond the first and last rows; ``repeat`` [false] wraps time modulo
  ``t_last - t_first`` (make the last row equal the first for a seamless loop).

Determinism: every model is a pure function of ``(seed, seq, t_send)``: the result
for a packet does not depend on the order or number of earlier calls, so packets lost
on the transport, resent or delivered out of order change nothing. Per-packet
randomness comes from blocks of :data:`_BLOCK` uniforms, block ``b`` drawn from
``np.random.default_rng([seed, salt, b])`` and indexed by ``seq``; the random walk's
epoch ``e`` comes from ``default_rng([seed, salt, e, ...])``. Give each direction its
own seed (for instance ``[seed, 0]`` and ``[seed, 1]`` hashed to two ints by the
caller): two directions with the same seed and parameters get the same delays.

A model's :attr:`DelayModel.bounds` gives the worst-case one-way delay; the sum over
both directions is the round-trip bound ``d_rt`` of the stability tuning (Sec. 4.4).
"""

from __future__ import annotations

import hashlib
import inspect
import math
from abc import ABC, abstractmethod
from bisect import bisect_right
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from teleop.common.errors import ConfigError
from teleop.common.validate import boolean as _boolean
from teleop.common.validate import check_seed as _check_seed
from teleop.common.validate import choice as _choice
from teleop.common.validate import number as _number

__all__ = [
    "DELAY_MODELS",
    "ConstantDelay",
    "DelayModel",
    "JitterDelay",
    "TraceDelay",
    "VariableDelay",
    "make_delay_model",
]

#: Packets per block of pre-generated per-packet randomness.
_BLOCK = 1024
#: Blocks kept in a model's cache (the current one plus recent ones).
_KEEP_BLOCKS = 8
#: Shortest segment of the random walk [s] (bounds the segments per second).
_MIN_SEGMENT = 0.01
#: Shortest epoch of the random walk [s].
_MIN_EPOCH = 10.0
#: Random-walk targets drawn per epoch before it heads for its end boundary.
_WALK_RETRIES = 8

# Salts keep the streams of different models apart for one seed (ASCII tags).
_SALT_JITTER = 0x4A495454  # "JITT"
_SALT_WALK = 0x57414C4B  # "WALK"


#: Constructor arguments supplied by the factory, never read from the table.
_CONTEXT_ARGS = frozenset({"seed", "key", "base_dir"})


def _build(
    registry: Mapping[str, type],
    params: Mapping[str, Any],
    *,
    key: str,
    what: str,
    context: Mapping[str, Any],
) -> Any:
    """Builds a registered model from its config table.

    The table's keys other than ``kind`` are the keyword-only arguments of the
    model's constructor; the factory checks that none is unknown or missing, then the
    constructor checks types and ranges.

    Args:
        registry: config name -> model class.
        params: the table (``kind`` plus the model's keys).
        key: dotted key of the table, prefixed to every error's key.
        what: "delay" or "loss", for messages.
        context: arguments given by the caller (``seed``, ``base_dir``); each is
            passed to the constructors that accept it.

    Returns:
        The model.

    Raises:
        ConfigError: naming the offending dotted key.
    """
    known = ", ".join(sorted(registry))
    if not isinstance(params, Mapping):
        raise ConfigError(key, f"must be a table, got {type(params).__name__}")
    if "kind" not in params:
        raise ConfigError(f"{key}.kind", f"missing {what} model kind; known: {known}")
    kind = params["kind"]
    if not isinstance(kind, str) or kind not in registry:
        raise ConfigError(f"{key}.kind", f"unknown {what} model {kind!r}; known: {known}")
    cls = registry[kind]
    signature = inspect.signature(cls.__init__)
    accepted = {
        name: p
        for name, p in signature.parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and name not in _CONTEXT_ARGS
    }
    for name in params:
        if name != "kind" and name not in accepted:
            raise ConfigError(
                f"{key}.{name}",
                f"unknown key for {what} model {kind!r}; known: "
                f"{', '.join(['kind', *sorted(accepted)])}",
            )
    for name, p in accepted.items():
        if p.default is inspect.Parameter.empty and name not in params:
            raise ConfigError(f"{key}.{name}", f"missing, required by {what} model {kind!r}")
    kwargs = {name: value for name, value in params.items() if name != "kind"}
    for name, value in context.items():
        if name in signature.parameters:
            kwargs[name] = value
    return cls(**kwargs, key=key)


class _BlockCache:
    """Per-packet values from counter-based blocks of uniforms.

    Block ``b`` holds the values of ``seq`` in ``[b * _BLOCK, (b + 1) * _BLOCK)``:
    ``transform(default_rng([seed, salt, b]).random(_BLOCK))``. A value is therefore
    a pure function of ``(seed, salt, seq)``; the cache only saves regeneration.
    """

    __slots__ = ("_b", "_blocks", "_cur", "_salt", "_seed", "_transform")

    def __init__(self, seed: int, salt: int, transform: Callable[[np.ndarray], np.ndarray]) -> None:
        self._seed = seed
        self._salt = salt
        self._transform = transform
        self._blocks: dict[int, list[Any]] = {}
        self._b: int | None = None
        self._cur: list[Any] = []

    def value(self, seq: int) -> Any:
        """Returns the value of packet ``seq`` (>= 0)."""
        b, i = divmod(seq, _BLOCK)
        if b != self._b:
            self._load(b, seq)
        return self._cur[i]

    def _load(self, b: int, seq: int) -> None:
        if b < 0:
            raise ValueError(f"seq must be >= 0, got {seq}")
        block = self._blocks.pop(b, None)  # re-inserted last: least recently used first
        if block is None:
            u = np.random.default_rng([self._seed, self._salt, b]).random(_BLOCK)
            block = self._transform(u).tolist()
        if len(self._blocks) >= _KEEP_BLOCKS:
            del self._blocks[next(iter(self._blocks))]
        self._blocks[b] = block
        self._b = b
        self._cur = block


# --------------------------------------------------------------------------------------
# Models.


class DelayModel(ABC):
    """Per-direction one-way delay [s] injected by the channel.

    Attributes:
        kind: the config name of the model (key of :data:`DELAY_MODELS`).
        keeps_order: True when delivery times ``t_send + delay(seq, t_send)`` are
            non-decreasing in ``t_send`` for packets sent in ``seq`` order, so packets
            never overtake each other.
    """

    kind: ClassVar[str]
    keeps_order: bool

    @abstractmethod
    def delay(self, seq: int, t_send: float) -> float:
        """Returns the one-way delay of a packet.

        Args:
            seq: the packet's sequence number (0, 1, 2, ...).
            t_send: the sender's clock when it was sent [s].

        Returns:
            The delay [s], within :attr:`bounds`; a pure function of the model's
            parameters, seed, ``seq`` and ``t_send``.
        """

    @property
    @abstractmethod
    def bounds(self) -> tuple[float, float]:
        """(d_min, d_max) [s]: the range the model can produce (d_max may be inf)."""

    @abstractmethod
    def __repr__(self) -> str:
        """All parameters, so that a log's metadata says what ran."""


class ConstantDelay(DelayModel):
    """The same delay for every packet.

    Args:
        d: the delay [s], >= 0.
        key: dotted config key of the model's table, for error messages.

    Raises:
        ConfigError: ``d`` is not a finite number >= 0.
    """

    kind = "constant"
    keeps_order = True

    def __init__(self, *, d: float, key: str = "delay") -> None:
        self._d = _number(d, f"{key}.d", lo=0.0)

    def delay(self, seq: int, t_send: float) -> float:
        return self._d

    @property
    def bounds(self) -> tuple[float, float]:
        return (self._d, self._d)

    def __repr__(self) -> str:
        return f"ConstantDelay(d={self._d!r})"


class VariableDelay(DelayModel):
    """Time-varying, rate-limited delay d(t) in [d_min, d_max] (thesis Sec. 4.6).

    The thesis injects "a variable communication delay between 20 ms and 200 ms" in
    each direction, a 400 ms worst-case round trip. ``|d'(t)| <= rate < 1`` keeps
    ``t + d(t)`` strictly increasing, so packets keep their order. See the module
    docstring for the two profiles.

    Args:
        d_min: lowest delay [s], >= 0.
        d_max: highest delay [s], >= d_min.
        rate: largest |d'(t)| [s/s], in (0, 1).
        profile: "random_walk" or "sine".
        min_rate: random walk: smallest slope of a segment [s/s], in (0, rate];
            None means rate / 4.
        hold_max: random walk: longest hold at a reached target [s], >= 0.
        period: sine: period [s], > 0, with ``pi (d_max - d_min) / period <= rate``.
        phase: sine: phase at t = 0 [rad].
        seed: seed of the random walk (int >= 0).
        key: dotted config key of the model's table, for error messages.

    Raises:
        ConfigError: a parameter is out of range, or belongs to the other profile.
    """

    kind = "variable"
    keeps_order = True
    PROFILES: ClassVar[tuple[str, ...]] = ("random_walk", "sine")

    def __init__(
        self,
        *,
        d_min: float,
        d_max: float,
        rate: float = 0.5,
        profile: str = "random_walk",
        min_rate: float | None = None,
        hold_max: float | None = None,
        period: float | None = None,
        phase: float | None = None,
        seed: int = 0,
        key: str = "delay",
    ) -> None:
        self._seed = _check_seed(seed)
        self._profile = _choice(profile, f"{key}.profile", self.PROFILES)
        self._d_min = _number(d_min, f"{key}.d_min", lo=0.0)
        self._d_max = _number(d_max, f"{key}.d_max", lo=0.0)
        if self._d_max < self._d_min:
            raise ConfigError(
                f"{key}.d_max", f"must be >= d_min = {self._d_min:g}, got {self._d_max:g}"
            )
        self._rate = _number(rate, f"{key}.rate", lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        self._span = self._d_max - self._d_min
        others = (
            {"period": period, "phase": phase}
            if self._profile == "random_walk"
            else {"min_rate": min_rate, "hold_max": hold_max}
        )
        for name, value in others.items():
            if value is not None:
                raise ConfigError(f"{key}.{name}", f"not a key of profile {self._profile!r}")
        if self._profile == "sine":
            if period is None:
                raise ConfigError(f"{key}.period", "missing, required by profile 'sine'")
            self._period = _number(period, f"{key}.period", lo=0.0, lo_open=True)
            self._phase = 0.0 if phase is None else _number(phase, f"{key}.phase")
            self._mid = 0.5 * (self._d_min + self._d_max)
            self._amp = 0.5 * self._span
            self._omega = 2.0 * math.pi / self._period
            slope = self._amp * self._omega
            if slope > self._rate:
                raise ConfigError(
                    f"{key}.period",
                    f"max slope 2 pi amp / period = {slope:g} exceeds rate = {self._rate:g}; "
                    f"need period >= {2.0 * math.pi * self._amp / self._rate:g} s",
                )
        else:
            self._min_rate = (
                0.25 * self._rate
                if min_rate is None
                else _number(min_rate, f"{key}.min_rate", lo=0.0, lo_open=True)
            )
            if self._min_rate > self._rate:
                raise ConfigError(
                    f"{key}.min_rate",
                    f"must be <= rate = {self._rate:g}, got {self._min_rate:g}",
                )
            self._hold_max = (
                0.0 if hold_max is None else _number(hold_max, f"{key}.hold_max", lo=0.0)
            )
            # Long enough that any boundary level reaches any other within the epoch.
            self._epoch_len = max(_MIN_EPOCH, 4.0 * self._span / self._rate)
            self._epochs: dict[int, tuple[list[float], list[float], list[float]]] = {}
            self._e = -1
            self._T: list[float] = []
            self._L: list[float] = []
            self._S: list[float] = []

    def delay(self, seq: int, t_send: float) -> float:
        if t_send - t_send != 0.0:
            raise ValueError(f"t_send must be finite, got {t_send!r}")
        t = max(0.0, t_send)
        if self._profile == "sine":
            d = self._mid + self._amp * math.sin(self._omega * t + self._phase)
        else:
            e, u = divmod(t, self._epoch_len)
            if e != self._e:
                self._load(int(e))
            T = self._T
            i = bisect_right(T, u) - 1
            if i >= len(T) - 1:  # u == epoch length after rounding
                i = len(T) - 2
            d = self._L[i] + self._S[i] * (u - T[i])
        # Rounding must not leave the advertised bounds.
        if d > self._d_max:
            return self._d_max
        if d < self._d_min:
            return self._d_min
        return d

    def _boundary(self, e: int) -> float:
        """Level at the start of epoch ``e`` [s]."""
        u = np.random.default_rng([self._seed, _SALT_WALK, e, 1]).random()
        return self._d_min + self._span * float(u)

    def _load(self, e: int) -> None:
        """Makes epoch ``e`` current, generating it if it is not cached."""
        seg = self._epochs.get(e)
        if seg is None:
            seg = self._generate(e)
            if len(self._epochs) >= 4:
                del self._epochs[next(iter(self._epochs))]
            self._epochs[e] = seg
        self._e = e
        self._T, self._L, self._S = seg

    def _generate(self, e: int) -> tuple[list[float], list[float], list[float]]:
        """Knots (local times [s], levels [s]) and slopes of epoch ``e``."""
        end = self._epoch_len
        start, final = self._boundary(e), self._boundary(e + 1)
        T, L = [0.0], [start]
        if self._span > 0.0:
            rng = np.random.default_rng([self._seed, _SALT_WALK, e, 0])
            lo, span, hold_max = self._d_min, self._span, self._hold_max
            r_lo, r_span = self._min_rate, self._rate - self._min_rate
            # The final segment runs at |final - level| / (end - t) <= r_end < rate.
            r_end = self._rate * (1.0 - 1e-9)
            t, level, misses = 0.0, start, 0
            draws: list[float] = []
            while misses < _WALK_RETRIES:
                if len(draws) < 3:
                    draws = rng.random(192).tolist()
                target = lo + span * draws.pop()
                slope = r_lo + r_span * draws.pop()
                hold = hold_max * draws.pop()
                t1 = t + max(abs(target - level) / slope, _MIN_SEGMENT)
                if t1 + abs(final - target) / r_end + _MIN_SEGMENT > end:
                    misses += 1
                    continue
                misses = 0
                t, level = t1, target
                T.append(t)
                L.append(level)
                if (
                    hold >= _MIN_SEGMENT
                    and t + hold + abs(final - level) / r_end + _MIN_SEGMENT <= end
                ):
                    t += hold
                    T.append(t)
                    L.append(level)
        T.append(end)
        L.append(final)
        S = [(L[k + 1] - L[k]) / (T[k + 1] - T[k]) for k in range(len(T) - 1)]
        return T, L, S

    @property
    def bounds(self) -> tuple[float, float]:
        return (self._d_min, self._d_max)

    def __repr__(self) -> str:
        head = (
            f"VariableDelay(profile={self._profile!r}, d_min={self._d_min!r}, "
            f"d_max={self._d_max!r}, rate={self._rate!r}"
        )
        if self._profile == "sine":
            return f"{head}, period={self._period!r}, phase={self._phase!r})"
        return (
            f"{head}, min_rate={self._min_rate!r}, hold_max={self._hold_max!r}, "
            f"seed={self._seed!r})"
        )


class JitterDelay(DelayModel):
    """A base delay plus independent per-packet jitter; packets may overtake.

    ``d = base + X`` with X drawn per packet from ``distribution``: "uniform" on
    ``[0, spread]``, or "exponential" with scale ``mean`` truncated at ``max``
    (inverse-CDF sampling, so X never exceeds ``max``). Note that with a receiver
    keeping only the newest packet, overtaking shrinks the effective delay towards
    ``base``; use :class:`VariableDelay` for the thesis's variable delay.

    Args:
        base: the delay every packet has [s], >= 0.
        distribution: "uniform" or "exponential".
        spread: uniform: width of the jitter [s], >= 0.
        mean: exponential: scale of the untruncated exponential [s], > 0.
        max: exponential: truncation of X [s], > 0 (``inf``: untruncated).
        seed: seed of the per-packet draws (int >= 0).
        key: dotted config key of the model's table, for error messages.

    Raises:
        ConfigError: a parameter is missing, out of range, or belongs to the other
            distribution.
    """

    kind = "jitter"
    DISTRIBUTIONS: ClassVar[tuple[str, ...]] = ("uniform", "exponential")

    def __init__(
        self,
        *,
        base: float = 0.0,
        distribution: str = "uniform",
        spread: float | None = None,
        mean: float | None = None,
        max: float | None = None,  # the TOML key shadows the builtin here
        seed: int = 0,
        key: str = "delay",
    ) -> None:
        self._seed = _check_seed(seed)
        self._base = _number(base, f"{key}.base", lo=0.0)
        self._dist = _choice(distribution, f"{key}.distribution", self.DISTRIBUTIONS)
        own, others = (
            (("spread",), {"mean": mean, "max": max})
            if self._dist == "uniform"
            else (("mean", "max"), {"spread": spread})
        )
        for name, value in others.items():
            if value is not None:
                raise ConfigError(f"{key}.{name}", f"not a key of distribution {self._dist!r}")
        values = {"spread": spread, "mean": mean, "max": max}
        for name in own:
            if values[name] is None:
                raise ConfigError(
                    f"{key}.{name}", f"missing, required by distribution {self._dist!r}"
                )
        base_ = self._base
        if self._dist == "uniform":
            self._spread = _number(spread, f"{key}.spread", lo=0.0)
            width = self._spread
            self._hi = base_ + width

            def transform(u: np.ndarray) -> np.ndarray:
                return base_ + width * u

        else:
            self._mean = _number(mean, f"{key}.mean", lo=0.0, lo_open=True)
            self._max = _number(max, f"{key}.max", lo=0.0, lo_open=True, allow_inf=True)
            scale = self._mean
            mass = -math.expm1(-self._max / scale)  # P(X_untruncated <= max)
            top = self._max
            self._hi = base_ + self._max

            def transform(u: np.ndarray) -> np.ndarray:
                return base_ + np.minimum(-scale * np.log1p(-mass * u), top)

        self.keeps_order = self._hi == self._base
        self._draws = _BlockCache(self._seed, _SALT_JITTER, transform)

    def delay(self, seq: int, t_send: float) -> float:
        return self._draws.value(seq)

    @property
    def bounds(self) -> tuple[float, float]:
        return (self._base, self._hi)

    def __repr__(self) -> str:
        if self._dist == "uniform":
            tail = f"spread={self._spread!r}"
        else:
            tail = f"mean={self._mean!r}, max={self._max!r}"
        return (
            f"JitterDelay(base={self._base!r}, distribution={self._dist!r}, {tail}, "
            f"seed={self._seed!r})"
        )


class TraceDelay(DelayModel):
    """Delays replayed from a CSV file of ``t,delay`` rows [s].

    Linear interpolation between rows, held beyond the first and last ones; with
    ``repeat`` the time wraps modulo ``t_last - t_first``. ``keeps_order`` is True
    when ``t + delay`` never decreases along the trace (slopes >= -1, and with
    ``repeat`` the wrap does not step the delay down).

    Args:
        path: the CSV file; a relative path is taken from ``base_dir``.
        repeat: loop the trace.
        base_dir: directory of the scenario file; None means the current directory.
        key: dotted config key of the model's table, for error messages.

    Raises:
        ConfigError: naming ``{key}.path`` (with file and line) when the file is
            missing, unreadable, empty or malformed (not two numbers, t not strictly
            increasing, a negative or non-finite value); ``{key}.repeat`` when a
            one-row trace is asked to repeat.
    """

    kind = "trace"

    def __init__(
        self,
        *,
        path: str,
        repeat: bool = False,
        base_dir: Path | None = None,
        key: str = "delay",
    ) -> None:
        pkey = f"{key}.path"
        if not isinstance(path, (str, Path)):
            raise ConfigError(pkey, f"must be a string, got {type(path).__name__} {path!r}")
        self._repeat = _boolean(repeat, f"{key}.repeat")
        file = Path(path)
        if not file.is_absolute():
            file = (Path.cwd() if base_dir is None else Path(base_dir)) / file
        self._path = file
        try:
            raw = file.read_bytes()
            text = raw.decode("utf-8")
        except OSError as exc:
            raise ConfigError(
                pkey, f"cannot read trace file {str(file)!r}: {exc.strerror or exc}"
            ) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(pkey, f"trace file {str(file)!r} is not UTF-8 text: {exc}") from exc
        self._digest = hashlib.sha256(raw).hexdigest()[:12]
        T, D = self._parse(text, file, pkey)
        if self._repeat and len(T) < 2:
            raise ConfigError(
                f"{key}.repeat", f"trace {str(file)!r} has one row; repeating needs two"
            )
        self._T, self._D = T, D
        self._S = [(D[k + 1] - D[k]) / (T[k + 1] - T[k]) for k in range(len(T) - 1)]
        self._t0, self._tn = T[0], T[-1]
        self._d0, self._dn = D[0], D[-1]
        self._period = self._tn - self._t0
        self.keeps_order = all(T[k + 1] + D[k + 1] >= T[k] + D[k] for k in range(len(T) - 1)) and (
            not self._repeat or self._d0 >= self._dn
        )

    @staticmethod
    def _parse(text: str, file: Path, pkey: str) -> tuple[list[float], list[float]]:
        T: list[float] = []
        D: list[float] = []
        header_allowed = True
        for lineno, line in enumerate(text.splitlines(), start=1):
            body = line.split("#", 1)[0].strip()
            if not body:
                continue
            where = f"{str(file)!r} line {lineno}"
            fields = [f.strip() for f in body.split(",")]
            values: list[float | None] = []
            for f in fields:
                try:
                    values.append(float(f))
                except ValueError:
                    values.append(None)
            if header_allowed and all(x is None for x in values):
                header_allowed = False
                continue
            header_allowed = False
            if len(fields) != 2 or None in values:
                raise ConfigError(pkey, f"{where}: expected 't,delay' (two numbers), got {body!r}")
            t, d = values
            assert t is not None and d is not None
            if not (math.isfinite(t) and math.isfinite(d)):
                raise ConfigError(pkey, f"{where}: values must be finite, got {body!r}")
            if d < 0.0:
                raise ConfigError(pkey, f"{where}: delay must be >= 0, got {d:g}")
            if T and t <= T[-1]:
                raise ConfigError(
                    pkey, f"{where}: t = {t:g} does not increase (previous row t = {T[-1]:g})"
                )
            T.append(t)
            D.append(d)
        if not T:
            raise ConfigError(pkey, f"trace file {str(file)!r} has no data rows")
        return T, D

    def delay(self, seq: int, t_send: float) -> float:
        if t_send - t_send != 0.0:
            raise ValueError(f"t_send must be finite, got {t_send!r}")
        t = t_send
        if self._repeat:
            t = self._t0 + (t - self._t0) % self._period
        if t <= self._t0:
            return self._d0
        if t >= self._tn:
            return self._dn
        T = self._T
        i = bisect_right(T, t) - 1
        return self._D[i] + self._S[i] * (t - T[i])

    @property
    def bounds(self) -> tuple[float, float]:
        return (min(self._D), max(self._D))

    def __repr__(self) -> str:
        return (
            f"TraceDelay(path={str(self._path)!r}, repeat={self._repeat!r}, rows={len(self._T)}, "
            f"sha256={self._digest!r})"
        )


#: Delay models by config name (``params["kind"]``).
DELAY_MODELS: dict[str, type[DelayModel]] = {
    cls.kind: cls for cls in (ConstantDelay, VariableDelay, JitterDelay, TraceDelay)
}


def make_delay_model(
    params: Mapping[str, Any], *, seed: int, key: str = "delay", base_dir: Path | None = None
) -> DelayModel:
    """Builds the delay model a config table names.

    Args:
        params: the table: ``kind`` plus that model's keys (see the module docstring).
        seed: seed of the model's randomness (int >= 0); use one per direction.
        key: dotted key of the table, prefixed to every error's key
            (``"channel.master_to_slave.delay"``).
        base_dir: directory that relative trace paths are taken from (the scenario
            file's); None means the current directory.

    Returns:
        The model, fully validated: nothing fails later.

    Raises:
        ConfigError: naming the dotted key of the first bad value (unknown kind or
            key, missing key, wrong type, out of range, bad trace file).
        TypeError: ``seed`` is not an int.
        ValueError: ``seed`` is negative.
    """
    _check_seed(seed)
    return _build(
        DELAY_MODELS, params, key=key, what="delay", context={"seed": seed, "base_dir": base_dir}
    )


def max_delay(scenario: Any, direction: str) -> float:
    """Upper bound of a scenario's delay model in one direction [s] (stability checks).

    Args:
        scenario: a :class:`teleop.common.scenario.config.Scenario`.
        direction: ``"master_to_slave"`` or ``"slave_to_master"``.
    """
    d = getattr(scenario.channel, direction)
    return make_delay_model(d.delay, seed=0, key=f"channel.{direction}.delay",
                            base_dir=Path(scenario.base_dir)).bounds[1]
