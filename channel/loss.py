"""Per-direction packet loss models injected by the channel.

The channel asks its direction's model, once per packet, whether the packet is
dropped: ``model.lost(seq)``. Models are picked by name from :data:`LOSS_MODELS` with
:func:`make_loss_model`, from a TOML table such as::

    [channel.master_to_slave.loss]
    kind = "gilbert_elliott"   # none | bernoulli | gilbert_elliott
    p_gb = 0.01                # good -> bad, per packet
    p_bg = 0.25                # bad -> good, per packet: mean burst 1 / p_bg = 4 packets

Keys of each kind (defaults in brackets):

- ``none``: no keys; nothing is lost.
- ``bernoulli``: ``p`` (required, in [0, 1)): each packet lost independently.
- ``gilbert_elliott``: a two-state Markov chain over ``seq`` (Gilbert-Elliott burst
  model). ``p_gb`` (required, in [0, 1]) is the good -> bad transition probability
  per packet, ``p_bg`` (required, in (0, 1]) the bad -> good one; in state good a
  packet is lost with probability ``loss_good`` [0.0] (in [0, 1)), in state bad with
  ``loss_bad`` [1.0] (in [0, 1]). The stationary probabilities are
  ``pi_bad = p_gb / (p_gb + p_bg)`` and ``pi_good = 1 - pi_bad``; the loss rate is
  ``pi_good loss_good + pi_bad loss_bad``, and with the defaults a loss burst lasts
  ``1 / p_bg`` packets on average. The chain starts from its stationary distribution,
  and starts afresh from it every :data:`_EPOCH` blocks (see below).

Determinism: ``lost(seq)`` is a pure function of the seed and ``seq``, whatever the
order or number of earlier calls. Bernoulli draws come in counter-based blocks of
:data:`teleop.channel.delay._BLOCK` packets, block ``b`` from
``np.random.default_rng([seed, salt, b])``. The Gilbert-Elliott chain is generated
in ``seq`` order within an *epoch* of :data:`_EPOCH` blocks (262144 packets, 4.4 min
at 1 kHz), one block at a time from ``default_rng([seed, salt, b])`` and the state it
starts in; each epoch ``e`` starts from the stationary distribution
(``default_rng([seed, start_salt, e])``), so deciding any ``seq`` costs at most one
epoch's blocks, whatever its value (a hostile sequence number cannot make the
receiver generate every block before it). The chain is exact inside an epoch and
restarts, stationary, at its boundary. The state at every block boundary is kept
(one byte per block), so a block dropped from the cache is regenerated identically. Inside a block the
chain is drawn as alternating runs of geometric length (the sojourn times of the
chain), which is exact by the geometric distribution's lack of memory.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from teleop.channel.delay import (
    _BLOCK,
    _KEEP_BLOCKS,
    _BlockCache,
    _build,
    _check_seed,
    _number,
)

__all__ = [
    "LOSS_MODELS",
    "BernoulliLoss",
    "GilbertElliottLoss",
    "LossModel",
    "NoLoss",
    "make_loss_model",
]

# Salts keep the streams of different models apart for one seed (ASCII tags).
_SALT_BERNOULLI = 0x4245524E  # "BERN"
_SALT_GILBERT = 0x47494C42  # "GILB"
_SALT_GILBERT_START = 0x47535452  # "GSTR"

#: Blocks of one Gilbert-Elliott epoch (the chain restarts, stationary, at each).
_EPOCH = 256


class LossModel(ABC):
    """Per-direction packet loss injected by the channel.

    Attributes:
        kind: the config name of the model (key of :data:`LOSS_MODELS`).
    """

    kind: ClassVar[str]

    @abstractmethod
    def lost(self, seq: int) -> bool:
        """Returns whether packet ``seq`` (0, 1, 2, ...) is dropped.

        A pure function of the model's parameters, seed and ``seq``.
        """

    @property
    @abstractmethod
    def expected_rate(self) -> float:
        """Stationary probability that a packet is lost."""

    @abstractmethod
    def __repr__(self) -> str:
        """All parameters, so that a log's metadata says what ran."""


class NoLoss(LossModel):
    """Nothing is lost.

    Args:
        key: dotted config key of the model's table, for error messages (unused).
    """

    kind = "none"

    def __init__(self, *, key: str = "loss") -> None:
        pass

    def lost(self, seq: int) -> bool:
        return False

    @property
    def expected_rate(self) -> float:
        return 0.0

    def __repr__(self) -> str:
        return "NoLoss()"


class BernoulliLoss(LossModel):
    """Each packet lost independently with probability ``p``.

    Args:
        p: loss probability, in [0, 1).
        seed: seed of the draws (int >= 0).
        key: dotted config key of the model's table, for error messages.

    Raises:
        ConfigError: ``p`` is not a number in [0, 1).
    """

    kind = "bernoulli"

    def __init__(self, *, p: float, seed: int = 0, key: str = "loss") -> None:
        self._seed = _check_seed(seed)
        self._p = _number(p, f"{key}.p", lo=0.0, hi=1.0, hi_open=True)
        threshold = self._p
        self._draws = _BlockCache(self._seed, _SALT_BERNOULLI, lambda u: u < threshold)

    def lost(self, seq: int) -> bool:
        return self._draws.value(seq)

    @property
    def expected_rate(self) -> float:
        return self._p

    def __repr__(self) -> str:
        return f"BernoulliLoss(p={self._p!r}, seed={self._seed!r})"


class GilbertElliottLoss(LossModel):
    """Bursty loss from a two-state (good/bad) Markov chain over ``seq``.

    Args:
        p_gb: good -> bad transition probability per packet, in [0, 1].
        p_bg: bad -> good transition probability per packet, in (0, 1].
        loss_good: loss probability in state good, in [0, 1).
        loss_bad: loss probability in state bad, in [0, 1].
        seed: seed of the chain (int >= 0).
        key: dotted config key of the model's table, for error messages.

    Raises:
        ConfigError: a probability is not a number in its range.
    """

    kind = "gilbert_elliott"

    def __init__(
        self,
        *,
        p_gb: float,
        p_bg: float,
        loss_good: float = 0.0,
        loss_bad: float = 1.0,
        seed: int = 0,
        key: str = "loss",
    ) -> None:
        self._seed = _check_seed(seed)
        self._p_gb = _number(p_gb, f"{key}.p_gb", lo=0.0, hi=1.0)
        self._p_bg = _number(p_bg, f"{key}.p_bg", lo=0.0, hi=1.0, lo_open=True)
        self._loss_good = _number(loss_good, f"{key}.loss_good", lo=0.0, hi=1.0, hi_open=True)
        self._loss_bad = _number(loss_bad, f"{key}.loss_bad", lo=0.0, hi=1.0)
        self._pi_bad = self._p_gb / (self._p_gb + self._p_bg)
        #: per epoch: chain state (1 = bad) of the first packet of each block generated so far
        self._starts: dict[int, bytearray] = {}
        self._blocks: dict[int, list[bool]] = {}
        self._b: int | None = None
        self._cur: list[bool] = []

    def lost(self, seq: int) -> bool:
        b, i = divmod(seq, _BLOCK)
        if b != self._b:
            self._load(b, seq)
        return self._cur[i]

    def _load(self, b: int, seq: int) -> None:
        if b < 0:
            raise ValueError(f"seq must be >= 0, got {seq}")
        block = self._blocks.pop(b, None)  # re-inserted last: least recently used first
        if block is None:
            # The chain is generated in order within the epoch: first the blocks before b.
            e, j = divmod(b, _EPOCH)
            starts = self._starts.get(e)
            if starts is None:
                start = np.random.default_rng([self._seed, _SALT_GILBERT_START, e]).random()
                starts = self._starts[e] = bytearray([int(start < self._pi_bad)])
            while len(starts) <= j:
                self._generate(e * _EPOCH + len(starts) - 1, starts)
            block = self._generate(b, starts)
        if len(self._blocks) >= _KEEP_BLOCKS:
            del self._blocks[next(iter(self._blocks))]
        self._blocks[b] = block
        self._b = b
        self._cur = block

    def _generate(self, b: int, starts: bytearray) -> list[bool]:
        """Loss flags of block ``b``; records the start state of block ``b + 1`` in its
        epoch's ``starts``."""
        n = _BLOCK + 1  # states of the block's packets and of the next block's first
        rng = np.random.default_rng([self._seed, _SALT_GILBERT, b])
        pairs = n // 2 + 1  # every run lasts >= 1 packet, so this many pairs cover n
        good = rng.geometric(self._p_gb, pairs) if self._p_gb > 0.0 else np.full(pairs, n)
        bad = rng.geometric(self._p_bg, pairs)
        u = rng.random(_BLOCK)
        j = b % _EPOCH
        first = starts[j]
        runs = np.empty(2 * pairs, dtype=np.int64)
        runs[0::2], runs[1::2] = (bad, good) if first else (good, bad)
        np.minimum(runs, n, out=runs)
        ends = np.cumsum(runs)
        m = int(np.searchsorted(ends, n)) + 1  # runs needed to cover n packets
        lengths = runs[:m]
        lengths[-1] -= ends[m - 1] - n
        states = np.zeros(m, dtype=bool)
        states[(0 if first else 1) :: 2] = True
        is_bad = np.repeat(states, lengths)
        if len(starts) == j + 1:
            starts.append(int(is_bad[_BLOCK]))
        p_loss = np.where(is_bad[:_BLOCK], self._loss_bad, self._loss_good)
        return (u < p_loss).tolist()

    @property
    def expected_rate(self) -> float:
        return (1.0 - self._pi_bad) * self._loss_good + self._pi_bad * self._loss_bad

    def __repr__(self) -> str:
        return (
            f"GilbertElliottLoss(p_gb={self._p_gb!r}, p_bg={self._p_bg!r}, "
            f"loss_good={self._loss_good!r}, loss_bad={self._loss_bad!r}, seed={self._seed!r})"
        )


#: Loss models by config name (``params["kind"]``).
LOSS_MODELS: dict[str, type[LossModel]] = {
    cls.kind: cls for cls in (NoLoss, BernoulliLoss, GilbertElliottLoss)
}


def make_loss_model(params: Mapping[str, Any], *, seed: int, key: str = "loss") -> LossModel:
    """Builds the loss model a config table names.

    Args:
        params: the table: ``kind`` plus that model's keys (see the module docstring).
        seed: seed of the model's randomness (int >= 0); use one per direction.
        key: dotted key of the table, prefixed to every error's key
            (``"channel.master_to_slave.loss"``).

    Returns:
        The model, fully validated: nothing fails later.

    Raises:
        ConfigError: naming the dotted key of the first bad value (unknown kind or
            key, missing key, wrong type, out of range).
        TypeError: ``seed`` is not an int.
        ValueError: ``seed`` is negative.
    """
    _check_seed(seed)
    return _build(LOSS_MODELS, params, key=key, what="loss", context={"seed": seed})
