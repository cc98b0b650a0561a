"""The recurrent networks of Sec. 6.2 (torch modules, batch-first, shape (B, T, F)).

- :class:`PredictorSRN`: Fig. 6.3, the position into an Elman layer of six sigmoid
  neurons, the velocity into another, both into a linear layer of six outputs: the
  normalised position and velocity one step (200 ms) ahead. ``use_velocity=False`` is
  the comparison network of Sec. 6.2.2 (position only, one hidden layer of 12).
- :class:`ClassifierSRN`: Fig. 6.5 top, 25 hidden neurons, its hidden state and its
  softmax output fed back; input state plus the predictor's output.
- :class:`ClassifierLSTM`: Fig. 6.5 bottom, an LSTM layer instead, no output feedback.

Every ``forward(x, state=None) -> (y, state)`` carries its recurrent state, so running a
sequence step by step gives the same outputs as running it whole. The classifiers
return log-probabilities (log-softmax) of the goal classes G0..Gn.

The classifiers standardise their inputs first, (x - shift) / scale per feature, with
fixed buffers set from the training samples (:meth:`_Standardised.standardise`): the
min-max normalised velocities have a spread of about 0.07 against about 0.5 for the
positions, which slows SGD down. The buffers are part of the weights file, so a saved
model carries them; the function class is unchanged (an affine map of the inputs).
"""

from __future__ import annotations

from ._torch import require_torch

torch = require_torch()
nn = torch.nn

__all__ = ["PredictorSRN", "ClassifierSRN", "ClassifierLSTM", "build", "KINDS"]


class PredictorSRN(nn.Module):
    """The 1-step-ahead trajectory predictor (Fig. 6.3); input (pos, vel), output (pos, vel)+."""

    def __init__(self, hidden: int = 6, use_velocity: bool = True, dim: int = 3) -> None:
        super().__init__()
        self.config = {"hidden": hidden, "use_velocity": use_velocity, "dim": dim}
        self.dim, self.use_velocity = dim, use_velocity
        self.in_pos = nn.Linear(dim, hidden)
        self.rec_pos = nn.Linear(hidden, hidden, bias=False)
        n_hidden = hidden
        if use_velocity:
            self.in_vel = nn.Linear(dim, hidden)
            self.rec_vel = nn.Linear(hidden, hidden, bias=False)
            n_hidden = 2 * hidden
        self.out = nn.Linear(n_hidden, 2 * dim)
        self.hidden = hidden

    def forward(self, x: "torch.Tensor", state: "torch.Tensor | None" = None, truncate: int = 0):
        """x: (B, T, 2 dim) normalised (pos, vel); state: (B, n_hidden) or None.

        ``truncate`` > 0 stops gradients through the recurrence every that many steps
        (truncated back-propagation through time).
        """
        B, T, _ = x.shape
        h = self.hidden
        s = x.new_zeros(B, self.out.in_features) if state is None else state
        ys = []
        for t in range(T):
            if truncate and t and t % truncate == 0:
                s = s.detach()
            hp = torch.sigmoid(self.in_pos(x[:, t, : self.dim]) + self.rec_pos(s[:, :h]))
            if self.use_velocity:
                hv = torch.sigmoid(self.in_vel(x[:, t, self.dim :]) + self.rec_vel(s[:, h:]))
                s = torch.cat([hp, hv], dim=1)
            else:
                s = hp
            ys.append(self.out(s))
        return torch.stack(ys, dim=1), s


class _Standardised(nn.Module):
    """Input standardisation buffers of a classifier (identity until :meth:`standardise`)."""

    def _init_standardisation(self, n_in: int) -> None:
        self.register_buffer("in_shift", torch.zeros(n_in))
        self.register_buffer("in_scale", torch.ones(n_in))

    @torch.no_grad()
    def standardise(self, mean, std) -> None:
        """Set the input shift and scale (per feature; a scale below 1e-6 is taken as 1)."""
        std = torch.as_tensor(std, dtype=self.in_scale.dtype)
        self.in_shift.copy_(torch.as_tensor(mean, dtype=self.in_shift.dtype))
        self.in_scale.copy_(torch.where(std < 1e-6, torch.ones_like(std), std))

    def _standardised(self, x: "torch.Tensor") -> "torch.Tensor":
        return (x - self.in_shift) / self.in_scale


class ClassifierSRN(_Standardised):
    """Elman classifier with hidden-state and output feedback (Fig. 6.5 top)."""

    def __init__(self, n_in: int = 12, hidden: int = 25, n_classes: int = 4) -> None:
        super().__init__()
        self.config = {"n_in": n_in, "hidden": hidden, "n_classes": n_classes}
        self._init_standardisation(n_in)
        self.n_classes = n_classes
        self.inp = nn.Linear(n_in + n_classes, hidden)
        self.rec = nn.Linear(hidden, hidden, bias=False)
        self.out = nn.Linear(hidden, n_classes)

    def forward(self, x: "torch.Tensor", state: tuple | None = None):
        B, T, _ = x.shape
        if state is None:
            h = x.new_zeros(B, self.rec.in_features)
            logp = torch.full((B, self.n_classes), -float(torch.log(torch.tensor(float(self.n_classes)))))
        else:
            h, logp = state
        x = self._standardised(x)
        ys = []
        for t in range(T):
            h = torch.tanh(self.inp(torch.cat([x[:, t], logp.exp()], dim=1)) + self.rec(h))
            logp = torch.log_softmax(self.out(h), dim=1)
            ys.append(logp)
        return torch.stack(ys, dim=1), (h, logp)


class ClassifierLSTM(_Standardised):
    """LSTM classifier (Fig. 6.5 bottom), no output feedback."""

    def __init__(self, n_in: int = 12, hidden: int = 25, n_classes: int = 4) -> None:
        super().__init__()
        self.config = {"n_in": n_in, "hidden": hidden, "n_classes": n_classes}
        self._init_standardisation(n_in)
        self.lstm = nn.LSTM(n_in, hidden, batch_first=True)
        self.out = nn.Linear(hidden, n_classes)

    def forward(self, x: "torch.Tensor", state: tuple | None = None):
        y, state = self.lstm(self._standardised(x), state)
        return torch.log_softmax(self.out(y), dim=-1), state


KINDS = {"predictor_srn": PredictorSRN, "classifier_srn": ClassifierSRN, "classifier_lstm": ClassifierLSTM}


def build(kind: str, config: dict) -> "nn.Module":
    """A network from its kind name and config (as saved in its metadata)."""
    if kind not in KINDS:
        raise KeyError(f"unknown network kind {kind!r}; known: {sorted(KINDS)}")
    return KINDS[kind](**config)
