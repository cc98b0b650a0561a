"""Training of the Sec. 6.2 networks.

- the predictor by Levenberg-Marquardt on (6.2) (torch has no LM optimiser: the
  residual Jacobian of the flattened weights is taken in forward mode with
  :func:`torch.func.jacfwd`, chunk by chunk, and the damped normal equations
  (J^T J + mu I) dw = -J^T r are solved with the usual mu x10 / /10 schedule), with
  truncated back-propagation through time and early stop after ``max_fail`` epochs
  without improvement of the validation MSE;
- the classifiers by SGD with momentum on the cross entropy (6.4), in batches of 100
  trajectories.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ._torch import require_torch
from .data import IntentData
from .normalise import Normaliser

torch = require_torch()

__all__ = [
    "fit_normaliser", "predictor_io", "classifier_inputs", "train_predictor_lm", "train_classifier",
    "TrainResult", "accuracy",
]


def fit_normaliser(data: IntentData) -> Normaliser:
    """Min-max of (pos, vel) over the real samples of a training set."""
    return Normaliser.fit(np.concatenate([data.pos, data.vel], axis=-1)[data.mask])


def predictor_io(data: IntentData, norm: Normaliser) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (noisy state), targets (the ideal state one step ahead) and mask, normalised.

    Shapes (N, T, 6), (N, T, 6), (N, T); the mask is true where a next sample exists.
    """
    x = norm(np.concatenate([data.pos, data.vel], axis=-1))
    clean = norm(np.concatenate([data.pos_clean, data.vel_clean], axis=-1))
    y = np.zeros_like(x)
    y[:, :-1] = clean[:, 1:]
    m = np.arange(x.shape[1])[None, :] < (data.length[:, None] - 1)
    return x * data.mask[..., None], y * m[..., None], m


def classifier_inputs(data: IntentData, norm: Normaliser, predictor: "torch.nn.Module | None") -> np.ndarray:
    """The classifiers' input: normalised state plus the predictor's output, (N, T, 12).

    Without a predictor the prediction half is zero (the 'w/o pred.' rows of Table 6.1).
    """
    x = norm(np.concatenate([data.pos, data.vel], axis=-1)) * data.mask[..., None]
    if predictor is None:
        pred = np.zeros_like(x)
    else:
        with torch.no_grad():
            pred = predictor(torch.as_tensor(x, dtype=torch.float64))[0].numpy()
    return np.concatenate([x, pred], axis=-1) * data.mask[..., None]


@dataclass
class TrainResult:
    """What a training run did; ``history`` rows are per epoch."""

    history: dict[str, list[float]] = field(default_factory=dict)
    best_epoch: int = 0
    epochs: int = 0
    seconds: float = 0.0
    stopped: str = ""

    def to_dict(self) -> dict:
        return {"history": self.history, "best_epoch": self.best_epoch, "epochs": self.epochs,
                "seconds": round(self.seconds, 2), "stopped": self.stopped}


def _flat(net: "torch.nn.Module") -> tuple[list[str], list[tuple[int, ...]], "torch.Tensor"]:
    names = [n for n, _ in net.named_parameters()]
    shapes = [tuple(p.shape) for _, p in net.named_parameters()]
    w = torch.cat([p.detach().reshape(-1) for _, p in net.named_parameters()])
    return names, shapes, w


def train_predictor_lm(
    net: "torch.nn.Module",
    train: tuple[np.ndarray, np.ndarray, np.ndarray],
    val: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    max_epochs: int = 100,
    max_fail: int = 6,
    truncate: int = 0,
    chunk: int = 100,
    mu0: float = 1e-3,
    mu_max: float = 1e10,
    max_seconds: float | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Levenberg-Marquardt on the prediction error (6.2); ``net`` is left at its best weights.

    ``train``/``val`` are (x, y, mask) from :func:`predictor_io`. The MSE is the mean over
    real samples and the 6 normalised outputs. ``max_seconds`` bounds the run (checked
    after each epoch; the stop reason says so).
    """
    from torch.func import functional_call, jacfwd

    net = net.double()
    names, shapes, w = _flat(net)
    sizes = [int(np.prod(s)) for s in shapes]

    def unflat(v: "torch.Tensor") -> dict:
        return {n: t.reshape(s) for n, t, s in zip(names, torch.split(v, sizes), shapes)}

    def residual(v, x, y, m):
        out, _ = functional_call(net, unflat(v), (x,), {"truncate": truncate})
        return ((out - y) * m[..., None]).reshape(-1)

    def tens(a):
        return tuple(torch.as_tensor(b, dtype=torch.float64) for b in a)

    xt, yt, mt = tens(train)
    xv, yv, mv = tens(val)
    n_t, n_v = float(mt.sum()) * yt.shape[-1], float(mv.sum()) * yv.shape[-1]
    jac = jacfwd(residual)

    def sse(v, x, y, m) -> float:
        with torch.no_grad():
            return float(sum((residual(v, x[i:i + 500], y[i:i + 500], m[i:i + 500]) ** 2).sum() for i in range(0, x.shape[0], 500)))

    res = TrainResult(history={"train_mse": [], "val_mse": [], "mu": []})
    t0 = time.perf_counter()
    mu = mu0
    e_tr = sse(w, xt, yt, mt)
    best_val, best_w, fails = sse(w, xv, yv, mv) / n_v, w.clone(), 0
    for epoch in range(1, max_epochs + 1):
        P = w.numel()
        JtJ = torch.zeros(P, P, dtype=torch.float64)
        Jtr = torch.zeros(P, dtype=torch.float64)
        for i in range(0, xt.shape[0], chunk):
            xc, yc, mc = xt[i:i + chunk], yt[i:i + chunk], mt[i:i + chunk]
            J = jac(w, xc, yc, mc)
            r = residual(w, xc, yc, mc).detach()
            keep = r != 0  # padded samples carry no information
            J, r = J[keep], r[keep]
            JtJ += J.T @ J
            Jtr += J.T @ r
        eye = torch.eye(P, dtype=torch.float64)
        while True:
            step = torch.linalg.solve(JtJ + mu * eye, -Jtr)
            e_new = sse(w + step, xt, yt, mt)
            if e_new < e_tr:
                w, e_tr, mu = w + step, e_new, max(mu / 10.0, 1e-20)
                break
            mu *= 10.0
            if mu > mu_max:
                break
        val_mse = sse(w, xv, yv, mv) / n_v
        res.history["train_mse"].append(e_tr / n_t)
        res.history["val_mse"].append(val_mse)
        res.history["mu"].append(mu)
        res.epochs = epoch
        if log:
            log(f"  LM epoch {epoch}: train MSE {e_tr / n_t:.3e}, val MSE {val_mse:.3e}, mu {mu:.1e}")
        if val_mse < best_val:
            best_val, best_w, fails, res.best_epoch = val_mse, w.clone(), 0, epoch
        else:
            fails += 1
        if mu > mu_max:
            res.stopped = "mu_max"
            break
        if fails >= max_fail:
            res.stopped = f"{max_fail} epochs without validation improvement"
            break
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            res.stopped = f"time budget {max_seconds:.0f} s"
            break
    else:
        res.stopped = "max_epochs"
    with torch.no_grad():
        for p, v in zip(net.parameters(), torch.split(best_w, sizes)):
            p.copy_(v.reshape(p.shape))
    res.seconds = time.perf_counter() - t0
    return res


def accuracy(logp: np.ndarray, labels: np.ndarray) -> float:
    """Share of real samples (label >= 0) whose most probable class is the label."""
    m = labels >= 0
    return float(np.mean(np.argmax(logp, axis=-1)[m] == labels[m]))


def train_classifier(
    net: "torch.nn.Module",
    train: tuple[np.ndarray, np.ndarray],
    val: tuple[np.ndarray, np.ndarray],
    *,
    epochs: int = 200,
    lr: float = 0.1,
    momentum: float = 0.9,
    batch: int = 100,
    patience: int = 30,
    clip: float = 1.0,
    cosine: bool = True,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """SGD with momentum on the cross entropy (6.4) in batches of ``batch`` trajectories.

    ``train``/``val`` are (inputs from :func:`classifier_inputs`, labels). Keeps the
    weights of the best validation loss; stops after ``patience`` epochs without one.
    ``cosine``: the learning rate follows a cosine from ``lr`` to ``lr / 100`` over ``epochs``.
    """
    net = net.float()
    xt, lt = torch.as_tensor(train[0], dtype=torch.float32), torch.as_tensor(train[1], dtype=torch.long)
    xv, lv = torch.as_tensor(val[0], dtype=torch.float32), torch.as_tensor(val[1], dtype=torch.long)
    opt = torch.optim.SGD(net.parameters(), lr=lr, momentum=momentum)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs, eta_min=lr / 100) if cosine else None
    g = torch.Generator().manual_seed(seed)
    nll = torch.nn.functional.nll_loss
    res = TrainResult(history={"train_loss": [], "val_loss": [], "val_accuracy": []})
    best = (float("inf"), {k: v.clone() for k, v in net.state_dict().items()})
    t0 = time.perf_counter()
    fails = 0
    for epoch in range(1, epochs + 1):
        net.train()
        perm = torch.randperm(xt.shape[0], generator=g)
        total, count = 0.0, 0
        for i in range(0, xt.shape[0], batch):
            idx = perm[i:i + batch]
            L = int((lt[idx] >= 0).sum(dim=0).nonzero().max()) + 1
            logp, _ = net(xt[idx, :L])
            loss = nll(logp.reshape(-1, logp.shape[-1]), lt[idx, :L].reshape(-1), ignore_index=-1)
            opt.zero_grad()
            loss.backward()
            if clip:
                torch.nn.utils.clip_grad_norm_(net.parameters(), clip)
            opt.step()
            n = int((lt[idx] >= 0).sum())
            total, count = total + float(loss.detach()) * n, count + n
        if sched is not None:
            sched.step()
        net.eval()
        with torch.no_grad():
            logp, _ = net(xv)
            vloss = float(nll(logp.reshape(-1, logp.shape[-1]), lv.reshape(-1), ignore_index=-1))
            vacc = accuracy(logp.numpy(), lv.numpy())
        res.history["train_loss"].append(total / count)
        res.history["val_loss"].append(vloss)
        res.history["val_accuracy"].append(vacc)
        res.epochs = epoch
        if log and (epoch % 10 == 0 or epoch == 1):
            log(f"  epoch {epoch}: train loss {total / count:.4f}, val loss {vloss:.4f}, val acc {vacc:.4f}")
        if vloss < best[0]:
            best, fails, res.best_epoch = (vloss, {k: v.clone() for k, v in net.state_dict().items()}), 0, epoch
        else:
            fails += 1
            if fails >= patience:
                res.stopped = f"{patience} epochs without validation improvement"
                break
    else:
        res.stopped = "max_epochs"
    net.load_state_dict(best[1])
    res.seconds = time.perf_counter() - t0
    return res
