"""The ``teleop intent train`` / ``eval`` pipeline: train every network of Sec. 6.2 on a
training set (early stopping on the first half of the validation set, as in the thesis),
and evaluate saved models on a set (Table 6.1, Figs. 6.4, 6.6-6.7).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ._torch import require_torch
from .bayes import bayes_log_posterior, fit_beta
from .data import IntentData, generate
from .metrics import classification_report
from ..errors import ConfigError
from .models import LoadedModel, load_model, save_model
from .oracle import direct_reach_accuracy, oracle_accuracy, oracle_predictor_floor
from .nets import ClassifierLSTM, ClassifierSRN, PredictorSRN
from .train import classifier_inputs, fit_normaliser, predictor_io, train_classifier, train_predictor_lm

torch = require_torch()

__all__ = ["TrainOptions", "train_all", "evaluate", "predictor_mse", "predictor_mse_detail"]


@dataclass(frozen=True)
class TrainOptions:
    """Sizes of one training run (defaults: minutes on one core)."""

    seed: int = 0  #: weight initialisation and batch order
    lm_epochs: int = 40  #: Levenberg-Marquardt epochs at most (early stop: 6 without improvement)
    lm_trajectories: int = 1000  #: training trajectories used by LM (its Jacobian is the cost)
    lm_seconds: float | None = None  #: time budget of one LM run (None: early stop or lm_epochs only)
    truncate: int = 10  #: truncated BPTT window of the predictor [samples]
    classifier_epochs: int = 150
    classifier_patience: int = 40
    lr_srn: float = 0.1
    lr_lstm: float = 0.5
    momentum: float = 0.9
    lstm_hidden: int = 25
    srn_hidden: int = 25
    augment: int = 0  #: extra classifier training trajectories, same spec, seed derived from the set's
    with_prediction: bool = True  #: feed the predictor's output to the classifiers
    networks: tuple[str, ...] = ("predictor", "predictor_pos", "srn", "lstm")  #: the others are loaded from ``out``
    resume: bool = False  #: start the networks from the weights in ``out`` (warm restart)
    augment_seed: int = 99  #: salt of the augmentation seed (a new one gives new extra trajectories)


def _predictor_sq_errors(model: LoadedModel, data: IntentData) -> tuple[np.ndarray, np.ndarray]:
    """Squared normalised errors (N, T, 6) of a predictor and the mask of samples with a target."""
    x, y, m = predictor_io(data, model.normaliser)
    with torch.no_grad():
        out, _ = model.net(torch.as_tensor(x, dtype=torch.float64))
    return (out.numpy() - y) ** 2, m


def predictor_mse(model: LoadedModel, data: IntentData) -> float:
    """Validation MSE (6.2) in normalised units: mean over samples and the 6 outputs.

    This is MATLAB's ``mse`` (mean over every output element), the smaller of the two
    readings of (6.2); :func:`predictor_mse_detail` also gives the other one.
    """
    e2, m = _predictor_sq_errors(model, data)
    return float(np.mean(e2[m]))


def predictor_mse_detail(model: LoadedModel, data: IntentData) -> dict:
    """Where a predictor's error comes from, all in normalised units.

    ``per_sample``: (6.2) read literally, mean over samples of ||xi - xi_hat||^2 (6 x the
    per-element figure); ``direct`` / ``with_change``: per element over the reaches without
    and with an on-the-fly goal change; ``after_first_5``: without each trajectory's first
    5 samples (the start, where the duration and so the acceleration are still unknown);
    ``position`` / ``velocity``: per element over those outputs only; ``by_class``: by the
    goal class of the predicted sample; ``noisy_targets``: against the measured next sample
    instead of the noise-free one (the targets are noise-free, "the ideal target
    prediction" of (6.2)); ``original_units``: the per-element errors in m^2 and m^2/s^2;
    ``noise_floor``: the per-element variance of the measurement noise in these units
    (what passing the measured state through would cost, with exact dynamics);
    ``oracle_floor``: :func:`~.oracle.oracle_predictor_floor`, a lower bound for any
    predictor on this set (None for sets without ``first_leg_duration``).
    """
    e2, m = _predictor_sq_errors(model, data)
    change = np.array([len(i.get("classes", [])) == 2 for i in data.info])
    late = m & (np.arange(m.shape[1])[None, :] >= 5)
    span = (model.normaliser.hi - model.normaliser.lo) / 2.0
    sig = np.concatenate([np.full(3, data.spec.noise_pos), np.full(3, data.spec.noise_vel)])
    target_cls = np.zeros_like(data.label)
    target_cls[:, :-1] = data.label[:, 1:]  # the class of the sample being predicted
    # the same predictions against the measured (noisy) next sample
    x, _, _ = predictor_io(data, model.normaliser)
    with torch.no_grad():
        out = model.net(torch.as_tensor(x, dtype=torch.float64))[0].numpy()
    noisy = model.normaliser(np.concatenate([data.pos, data.vel], axis=-1))
    e2n = (out[:, :-1] - noisy[:, 1:]) ** 2
    e2_units = e2 * span**2
    floor = oracle_predictor_floor(data, model.normaliser.hi - model.normaliser.lo)
    return {
        "per_element": float(np.mean(e2[m])),
        "per_sample": float(np.mean(e2.sum(-1)[m])),
        "position": float(np.mean(e2[m][:, :3])),
        "velocity": float(np.mean(e2[m][:, 3:])),
        "direct": float(np.mean(e2[~change][m[~change]])) if (~change).any() else None,
        "with_change": float(np.mean(e2[change][m[change]])) if change.any() else None,
        "by_class": {f"G{c}": float(np.mean(e2[m & (target_cls == c)])) for c in range(data.spec.n_classes)
                     if (m & (target_cls == c)).any()},
        "after_first_5": float(np.mean(e2[late])),
        "noisy_targets": float(np.mean(e2n[m[:, :-1]])),
        "original_units": {"position_m2": float(np.mean(e2_units[m][:, :3])),
                           "velocity_m2_s2": float(np.mean(e2_units[m][:, 3:]))},
        "noise_floor": float(np.mean((sig / span) ** 2)),
        "oracle_floor": floor,
    }


def train_all(train: IntentData, val: IntentData, out: str | Path, opts: TrainOptions = TrainOptions(),
              log: Callable[[str], None] = print) -> dict:
    """Train predictor, position-only predictor, SRN and LSTM classifiers; save them under ``out``."""
    torch.set_num_threads(1)
    out = Path(out)
    # Half the second set for validation (early stopping), the other half for test; the
    # sets list direct reaches first, so take every other trajectory to keep both kinds.
    early = val.subset(slice(0, None, 2))
    norm = fit_normaliser(train)
    lm_set = train.subset(slice(0, min(opts.lm_trajectories, len(train))))
    common = {"data": {"train_seed": train.seed, "val_seed": val.seed, "spec": asdict(train.spec)},
              "options": asdict(opts), "goals": [list(g) for g in train.spec.goals]}
    old = out / "training.json"
    summary: dict = json.loads(old.read_text()) if old.is_file() else {}
    preds = {}
    for name, use_vel, hidden in (("predictor", True, 6), ("predictor_pos", False, 12)):
        if name not in opts.networks:
            if (out / f"{name}.json").is_file():
                loaded = load_model(out / name)
                preds[name] = loaded.net
                norm = loaded.normaliser if name == "predictor" else norm  # the classifiers' inputs match it
                log(f"{name}: loaded from {out}")
            continue
        torch.manual_seed(opts.seed)
        net = PredictorSRN(hidden=hidden, use_velocity=use_vel)
        before = None
        if opts.resume and (out / f"{name}.json").is_file():
            prev = load_model(out / name)
            net = net.double()
            net.load_state_dict(prev.net.state_dict())
            norm_p, before = prev.normaliser, prev.meta.get("training")
            log(f"{name}: resuming from {out / name}.npz (its normalisation kept)")
        else:
            norm_p = norm
        log(f"{name}: Levenberg-Marquardt on {len(lm_set)} trajectories")
        res = train_predictor_lm(net, predictor_io(lm_set, norm_p), predictor_io(early, norm_p),
                                 max_epochs=opts.lm_epochs, truncate=opts.truncate, max_seconds=opts.lm_seconds, log=log)
        save_model(net, out / name, norm_p, {**common, "training": _rounds(before, res)})
        preds[name] = net
        norm = norm_p if name == "predictor" else norm
        summary[name] = {"val_mse": min(res.history["val_mse"]), "epochs": res.epochs, "seconds": round(res.seconds, 1),
                         "stopped": res.stopped}
        log(f"{name}: best val MSE {summary[name]['val_mse']:.3e} after {res.epochs} epochs, {res.seconds:.0f} s")
    ctrain = train
    if opts.augment:
        extra = generate(replace(train.spec, n_direct=opts.augment // 2, n_change=opts.augment - opts.augment // 2),
                         np.random.SeedSequence([*np.atleast_1d(train.seed).tolist(), opts.augment_seed]))
        ctrain = _concat(train, extra)
    if opts.with_prediction and "predictor" not in preds:
        raise ConfigError("networks", f"the classifiers need the predictor: train it or put it in {out}")
    pred = preds["predictor"] if opts.with_prediction else None
    xt = classifier_inputs(ctrain, norm, pred)
    xv = classifier_inputs(early, norm, pred)
    lt, lv = ctrain.label.astype(np.int64), early.label.astype(np.int64)
    n_classes = train.spec.n_classes
    real = ctrain.mask
    in_mean, in_std = xt[real].mean(axis=0), xt[real].std(axis=0)  # the classifiers' input standardisation
    for name, make, lr in (("srn", lambda: ClassifierSRN(12, opts.srn_hidden, n_classes), opts.lr_srn),
                           ("lstm", lambda: ClassifierLSTM(12, opts.lstm_hidden, n_classes), opts.lr_lstm)):
        if name not in opts.networks:
            continue
        torch.manual_seed(opts.seed)
        net = make()
        net.standardise(in_mean, in_std)
        before = None
        if opts.resume and (out / f"{name}.json").is_file():
            old = load_model(out / name)
            net.load_state_dict(old.net.state_dict())
            before = old.meta.get("training")
            log(f"{name}: resuming from {out / name}.npz")
        log(f"{name}: SGD + momentum on {len(ctrain)} trajectories, batches of 100")
        res = train_classifier(net, (xt, lt), (xv, lv), epochs=opts.classifier_epochs, lr=lr, momentum=opts.momentum,
                               patience=opts.classifier_patience, seed=opts.seed, log=log)
        save_model(net, out / name, norm, {**common, "with_prediction": opts.with_prediction,
                                           "classifier_trajectories": len(ctrain), "training": _rounds(before, res)})
        summary[name] = {"val_accuracy": res.history["val_accuracy"][res.best_epoch - 1], "epochs": res.epochs,
                         "seconds": round(res.seconds, 1), "stopped": res.stopped}
        log(f"{name}: val accuracy {summary[name]['val_accuracy']:.4f} after {res.epochs} epochs, {res.seconds:.0f} s")
    if "predictor" in opts.networks or not (out / "bayes.json").is_file():
        beta = fit_beta(train.pos, train.label, train.goals)
        (out / "bayes.json").write_text(json.dumps({"format": "teleop.intent.bayes/1", "beta": beta, **common}, indent=1))
        summary["bayes"] = {"beta": beta}
    (out / f"training{'' if set(opts.networks) == set(TrainOptions.networks) else '_' + '_'.join(opts.networks)}.json").write_text(json.dumps(summary, indent=1))
    return summary


def _rounds(before: dict | None, res) -> dict:
    """A training record; after a warm restart, one history over all rounds (Fig. 6.7)."""
    training = res.to_dict()
    if not before:
        return training
    return {**training, "history": {k: before["history"].get(k, []) + v for k, v in training["history"].items()},
            "epochs": before["epochs"] + res.epochs, "seconds": round(before["seconds"] + res.seconds, 2),
            "best_epoch": before["epochs"] + res.best_epoch, "rounds": before.get("rounds", 1) + 1}


def _concat(a: IntentData, b: IntentData) -> IntentData:
    T = max(a.label.shape[1], b.label.shape[1])

    def pad(x: np.ndarray, fill: float) -> np.ndarray:
        w = [(0, 0), (0, T - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        return np.pad(x, w, mode="edge") if fill is None else np.pad(x, w, constant_values=fill)

    return IntentData(
        np.concatenate([pad(a.pos, None), pad(b.pos, None)]), np.concatenate([pad(a.vel, 0.0), pad(b.vel, 0.0)]),
        np.concatenate([pad(a.pos_clean, None), pad(b.pos_clean, None)]),
        np.concatenate([pad(a.vel_clean, 0.0), pad(b.vel_clean, 0.0)]),
        np.concatenate([pad(a.label, -1), pad(b.label, -1)]), np.concatenate([a.length, b.length]),
        a.spec, [a.seed, b.seed], a.info + b.info,
    )


def classifier_logp(models: dict[str, LoadedModel], name: str, data: IntentData) -> np.ndarray:
    """Log-probabilities of a saved classifier over a set, shape (N, T, classes)."""
    m = models[name]
    pred = models["predictor"].net if m.meta.get("with_prediction", True) else None
    x = classifier_inputs(data, m.normaliser, pred)
    with torch.no_grad():
        return m.net(torch.as_tensor(x, dtype=torch.float32))[0].numpy().astype(float)


def evaluate(models: dict[str, LoadedModel], data: IntentData, beta: float | None = None) -> tuple[dict, dict]:
    """eval.json's content and the arrays the plots need."""
    t0 = time.perf_counter()
    report: dict = {"samples": int(data.mask.sum()), "trajectories": len(data), "data_seed": data.seed}
    arrays: dict = {}
    accuracy = {}
    for name in ("srn", "lstm"):
        if name in models:
            lp = classifier_logp(models, name, data)
            arrays[name] = lp
            rep = classification_report(lp, data.label)
            report[name] = rep
            accuracy[name] = rep["accuracy"]
    if beta is not None:
        lp = bayes_log_posterior(data.pos, data.goals, beta)
        arrays["bayes"] = lp
        report["bayes"] = {"beta": beta, **classification_report(lp, data.label)}
        accuracy["bayes"] = report["bayes"]["accuracy"]
    report["accuracy"] = accuracy
    # Upper bound for any classifier of these samples (an oracle told every generation
    # parameter but the end points, see oracle.py); None for sets from before it.
    report["oracle_accuracy"] = oracle_accuracy(data)
    # On the direct reaches: the Bayes posterior told x0 only, beside each network there.
    report["direct_reaches"] = {n: direct_reach_accuracy(data, arrays[n]) for n in ("srn", "lstm") if n in arrays}
    report["predictor_mse"] = {n: predictor_mse(models[n], data) for n in ("predictor", "predictor_pos") if n in models}
    report["predictor_mse_detail"] = {n: predictor_mse_detail(models[n], data) for n in ("predictor", "predictor_pos")
                                      if n in models}
    report["precision"] = {n: report[n]["precision"] for n in accuracy}
    report["recall"] = {n: report[n]["recall"] for n in accuracy}
    report["roc_auc"] = {n: report[n]["roc_auc"] for n in accuracy}
    report["targets"] = {"thesis_table_6_1": {"srn": [0.7535, 0.8013], "lstm": [0.9118, 0.9182]},
                         "thesis_predictor_val_mse": 2.9e-6, "thesis_predictor_pos_val_mse": 1.2e-5}
    report["seconds"] = round(time.perf_counter() - t0, 2)
    return report, arrays
