"""Saved networks: weights in ``NAME.npz``, kind, config, normalisation and training
metadata in ``NAME.json``; loaded by path. :func:`load_models` reads a directory of them
(default: the small models shipped in ``models/``), :class:`IntentEstimator` runs a
predictor and a classifier online, one 5 Hz sample at a time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ._torch import require_torch
from .nets import KINDS, build
from .normalise import Normaliser

torch = require_torch()

__all__ = ["FORMAT", "SHIPPED", "LoadedModel", "save_model", "load_model", "load_models", "IntentEstimator", "NAMES",
           "make_estimator"]

FORMAT = "teleop.intent.model/1"
SHIPPED = Path(__file__).parent / "models"
#: file names of a model directory -> role
NAMES = ("predictor", "predictor_pos", "srn", "lstm")


@dataclass
class LoadedModel:
    net: "torch.nn.Module"
    kind: str
    normaliser: Normaliser
    meta: dict = field(default_factory=dict)


def _kind_of(net: "torch.nn.Module") -> str:
    for k, cls in KINDS.items():
        if type(net) is cls:
            return k
    raise TypeError(f"not an intent network: {type(net).__name__}")


def save_model(net: "torch.nn.Module", path: str | Path, normaliser: Normaliser, meta: dict | None = None) -> Path:
    """Write ``path.npz`` and ``path.json`` (``path`` with or without suffix)."""
    p = Path(path).with_suffix("")
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().numpy() for k, v in net.state_dict().items()}
    dtype = str(next(net.parameters()).dtype).removeprefix("torch.")
    np.savez(p.with_suffix(".npz"), **state)
    doc = {"format": FORMAT, "kind": _kind_of(net), "config": net.config, "dtype": dtype,
           "normaliser": normaliser.to_dict(), **(meta or {})}
    p.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    return p.with_suffix(".npz")


def load_model(path: str | Path) -> LoadedModel:
    p = Path(path).with_suffix("")
    js, npz = p.with_suffix(".json"), p.with_suffix(".npz")
    for f in (js, npz):
        if not f.is_file():
            raise ConfigError("models", f"no such file: {f}")
    doc = json.loads(js.read_text())
    if doc.get("format") != FORMAT:
        raise ConfigError("models", f"{js}: not a {FORMAT} file")
    net = build(doc["kind"], doc["config"])
    net = net.double() if doc.get("dtype") == "float64" else net.float()
    with np.load(npz) as z:
        state = {k: torch.as_tensor(z[k]) for k in z.files}
    for k in ("in_shift", "in_scale"):  # files from before the classifiers' input standardisation
        if k in net.state_dict() and k not in state:
            state[k] = net.state_dict()[k]
    net.load_state_dict(state)
    net.eval()
    meta = {k: v for k, v in doc.items() if k not in ("format", "kind", "config", "normaliser", "dtype")}
    return LoadedModel(net, doc["kind"], Normaliser.from_dict(doc["normaliser"]), meta)


def load_models(directory: str | Path | None = None) -> dict[str, LoadedModel]:
    """The models found in ``directory`` (default: the shipped ones), by role name."""
    d = SHIPPED if directory is None else Path(directory)
    if not d.is_dir():
        raise ConfigError("models", f"no such directory: {d}")
    found = {n: load_model(d / n) for n in NAMES if (d / f"{n}.json").is_file()}
    if "predictor" not in found:
        raise ConfigError("models", f"{d}: no predictor.json/.npz")
    return found


@dataclass
class Estimate:
    """One online estimate, in the networks' workspace units [m], [m/s]."""

    probabilities: np.ndarray  #: p_G0 .. p_Gn
    predicted_position: np.ndarray  #: x_{k+1}, 200 ms ahead
    predicted_velocity: np.ndarray


class IntentEstimator:
    """The predictor and a classifier run one sample at a time (Sec. 6.2), states carried."""

    def __init__(self, predictor: LoadedModel, classifier: LoadedModel) -> None:
        self.predictor, self.classifier = predictor, classifier
        self.norm = predictor.normaliser
        self.reset()

    def reset(self) -> None:
        self._sp = None
        self._sc = None

    @torch.no_grad()
    def step(self, position: np.ndarray, velocity: np.ndarray) -> Estimate:
        x = self.norm(np.concatenate([position, velocity]))[None, None, :]
        pred, self._sp = self.predictor.net(torch.as_tensor(x, dtype=torch.float64), self._sp)
        xin = np.concatenate([x, pred.numpy()], axis=-1)
        logp, self._sc = self.classifier.net(torch.as_tensor(xin, dtype=torch.float32), self._sc)
        p = np.exp(logp.numpy()[0, 0].astype(float))
        state = self.norm.inverse(pred.numpy()[0, 0])
        return Estimate(p / p.sum(), state[:3], state[3:])


def make_estimator(directory: str | Path | None = None, classifier: str = "lstm") -> IntentEstimator:
    """An estimator from a model folder (default: the shipped models); picklable by reference."""
    models = load_models(directory)
    if classifier not in models:
        raise ConfigError("classifier", f"no {classifier} model in {directory or SHIPPED}")
    return IntentEstimator(models["predictor"], models[classifier])
