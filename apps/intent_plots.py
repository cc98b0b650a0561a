"""Plots of ``teleop intent eval``: Figs. 6.4, 6.6, 6.7 and 6.8 of the thesis (Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from teleop.common.intent.metrics import roc_curve  # noqa: E402


def _prediction(models: dict, data, out: Path) -> Path | None:
    import torch

    from teleop.common.intent.train import predictor_io

    # The longest trajectory with a goal change: motion stops and turns, as in Fig. 6.4.
    idx = [i for i, inf in enumerate(data.info) if len(inf["classes"]) == 2] or list(range(len(data)))
    i = max(idx, key=lambda j: data.length[j])
    n = int(data.length[i])
    sub = data.subset(slice(i, i + 1))
    t = np.arange(n) / data.spec.rate_hz
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name, style in (("predictor", "-"), ("predictor_pos", "-")):
        if name not in models:
            continue
        m = models[name]
        x, y, mask = predictor_io(sub, m.normaliser)
        with torch.no_grad():
            out_n = m.net(torch.as_tensor(x, dtype=torch.float64))[0].numpy()
        pred = m.normaliser.inverse(out_n)[0, : n - 1, 1]
        label = "pos. + vel. (Fig. 6.3)" if name == "predictor" else "pos. only, 12 hidden"
        a1.plot(t[1:], pred, style, label=label)
        a2.plot(t[1:], np.abs(pred - sub.pos_clean[0, 1:n, 1]) * 1e3, style, label=label)
    a1.plot(t[1:], sub.pos_clean[0, 1:n, 1], "k--", label="ideal")
    a1.set_ylabel("y [m]")
    a1.legend(fontsize=8)
    a2.set_ylabel("|error| [mm]")
    a2.set_xlabel("t [s] (prediction for t, made at t - 0.2 s)")
    fig.suptitle("Trajectory prediction with and without velocity input (Fig. 6.4)")
    fig.tight_layout()
    p = out / "prediction.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _confusion(report: dict, out: Path) -> Path:
    names = [n for n in ("srn", "lstm", "bayes") if n in report]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4))
    for ax, name in zip(np.atleast_1d(axes), names):
        C = np.asarray(report[name]["confusion"], dtype=float)
        n = C.shape[0]
        tot = C.sum()
        ax.imshow(C / C.sum(axis=0, keepdims=True), cmap="Blues", vmin=0, vmax=1)
        for r in range(n):
            for c in range(n):
                ax.text(c, r, f"{int(C[r, c])}\n{100 * C[r, c] / tot:.1f}%", ha="center", va="center", fontsize=7)
        prec = list(report[name]["precision"].values())
        rec = list(report[name]["recall"].values())
        for r in range(n):
            ax.text(n - 0.2, r, f"{100 * prec[r]:.1f}%", va="center", fontsize=7, color="green")
        for c in range(n):
            ax.text(c, n - 0.3, f"{100 * rec[c]:.1f}%", ha="center", fontsize=7, color="green")
        ax.text(n - 0.2, n - 0.3, f"{100 * report[name]['accuracy']:.1f}%", fontsize=8, weight="bold")
        labels = [f"G{i}" for i in range(n)]
        ax.set_xticks(range(n), labels)
        ax.set_yticks(range(n), labels)
        ax.set_xlim(-0.5, n + 0.5)
        ax.set_ylim(n + 0.3, -0.5)
        ax.set_xlabel("target class (last row: recall)")
        ax.set_ylabel("output class (last column: precision)")
        ax.set_title(name.upper())
    fig.suptitle("Confusion matrices, validation set (Fig. 6.6)")
    fig.tight_layout()
    p = out / "confusion.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _roc(arrays: dict, data, report: dict, out: Path) -> Path:
    names = [n for n in ("srn", "lstm", "bayes") if n in arrays]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4))
    m = data.label >= 0
    y = data.label[m].astype(int)
    for ax, name in zip(np.atleast_1d(axes), names):
        lp = arrays[name][m]
        for i in range(lp.shape[1]):
            fpr, tpr = roc_curve(lp[:, i], y == i)
            ax.plot(fpr, tpr, label=f"G{i} (AUC {report[name]['roc_auc'][f'G{i}']:.3f})")
        ax.plot([0, 1], [0, 1], "k:", lw=0.8)
        ax.set_xlabel("false positive rate")
        ax.set_ylabel("true positive rate")
        ax.set_title(name.upper())
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("ROC, one goal vs the rest (Fig. 6.6)")
    fig.tight_layout()
    p = out / "roc.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _loss(models: dict, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in ("lstm", "srn"):
        if name in models and "training" in models[name].meta:
            h = models[name].meta["training"]["history"]
            ax.semilogy(np.arange(1, len(h["train_loss"]) + 1), h["train_loss"], label=f"{name.upper()} train")
            ax.semilogy(np.arange(1, len(h["val_loss"]) + 1), h["val_loss"], "--", label=f"{name.upper()} validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("cross entropy (6.4) per sample")
    ax.set_title("Loss history (Fig. 6.7)")
    ax.legend()
    fig.tight_layout()
    p = out / "loss.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _sample(arrays: dict, data, out: Path) -> Path | None:
    if "lstm" not in arrays:
        return None
    idx = [i for i, inf in enumerate(data.info) if len(inf["classes"]) == 2 and min(inf["classes"]) > 0]
    if not idx:
        return None
    i = max(idx, key=lambda j: data.length[j])
    n = int(data.length[i])
    t = np.arange(n) / data.spec.rate_hz
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a1.plot(t, data.pos[i, :n])
    a1.set_ylabel("position [m]")
    a1.legend(["x", "y", "z"], fontsize=8)
    p = np.exp(arrays["lstm"][i, :n])
    for k in range(p.shape[1]):
        line, = a2.plot(t, p[:, k], label=f"G{k}")
        a2.plot(t, data.label[i, :n] == k, "--", color=line.get_color(), lw=0.8)
    a2.set_ylabel("goal probability (LSTM)")
    a2.set_xlabel("t [s]")
    a2.legend(fontsize=8)
    fig.suptitle("Intention inference on a trajectory with a goal change (Fig. 6.8)")
    fig.tight_layout()
    path = out / "probabilities.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_all(models: dict, data, report: dict, arrays: dict, out: Path) -> list[Path]:
    paths = [_prediction(models, data, out), _confusion(report, out), _roc(arrays, data, report, out),
             _loss(models, out), _sample(arrays, data, out)]
    return [p for p in paths if p is not None]


# ----------------------------------------------------------------- Sec. 6.4 experiment
def plot_experiment(first, rows: list[dict], summ: dict, a, beta: float | None, out: Path) -> list[Path]:
    """Figs. 6.10 (paths), 6.11 (velocity, prediction), 6.12 (probabilities, alpha), 6.13 (energy)."""
    paths = []
    r0, r1 = first
    L0, L1 = r0.log, r1.log
    # Fig. 6.10: paths with and without assistance.
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*L0["x"].T, label="without assistance")
    ax.plot(*L1["x"].T, label="with assistance")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=8)
    ax.set_title("Paths of subject 0 (Fig. 6.10)")
    paths.append(_save(fig, out / "fig6_10_paths.png"))
    # Fig. 6.11: velocity with assistance (dashed: the admittance part) and the prediction.
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t = L1["t"]
    for i, c in enumerate("xyz"):
        line, = a1.plot(t, L1["xd"][:, i], label=f"$\\dot x_{c}$")
        a1.plot(t, L1["xd_h"][:, i], "--", color=line.get_color(), lw=0.8)
        line, = a2.plot(t, L1["x"][:, i], label=c)
        s = r1.samples
        a2.plot(t[s] + 0.2, L1["x_pred"][s, i], ".", color=line.get_color(), ms=3)
    a1.set_ylabel("velocity [m/s]")
    a1.legend(fontsize=8, ncol=3)
    a1.set_title("Robot velocity with assistance; dashed: the admittance part (Fig. 6.11a)")
    a2.set_ylabel("position [m]")
    a2.set_xlabel("t [s]")
    a2.set_title("End-effector trajectory and the 200 ms prediction (dots) (Fig. 6.11b)")
    a2.legend(fontsize=8, ncol=3)
    paths.append(_save(fig, out / "fig6_11_velocity.png"))
    # Fig. 6.12: goal probabilities, Bayesian [123] vs network, and alpha.
    from teleop.common.intent.assist import arbitration
    from teleop.common.intent.bayes import bayes_log_posterior

    s = r1.samples
    ts = t[s]
    p_net = L1["p"][s]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    origin, size = np.array(a.workspace_origin), a.workspace_size
    if beta is not None:
        from teleop.common.intent.data import DEFAULT_GOALS

        xs = (L1["x"][s] - origin) / size
        p_b = np.zeros((len(s), len(DEFAULT_GOALS) + 1))
        starts = sorted(set([0, *r1.segment_starts, len(s)]))
        for b, e in zip(starts[:-1], starts[1:]):
            p_b[b:e] = np.exp(bayes_log_posterior(xs[None, b:e], np.array(DEFAULT_GOALS), beta)[0])
        for k in range(p_b.shape[1]):
            axes[0].plot(ts, p_b[:, k], label=f"G{k}")
        axes[2].plot(ts, [arbitration(p) for p in p_b], label="Bayesian [123]")
    axes[0].set_ylabel("p (Bayesian)")
    axes[0].legend(fontsize=8, ncol=4)
    for k in range(p_net.shape[1]):
        axes[1].plot(ts, p_net[:, k], label=f"G{k}")
    lab = L1["label"][s]
    for k in range(p_net.shape[1]):
        axes[1].plot(ts, lab == k, ":", color=f"C{k}", lw=0.8)
    axes[1].set_ylabel(f"p ({a.classifier.upper()})")
    axes[2].plot(ts, [arbitration(p) if np.all(np.isfinite(p)) else np.nan for p in p_net], label=a.classifier.upper())
    axes[2].set_ylabel("alpha (6.13)")
    axes[2].set_xlabel("t [s]")
    axes[2].legend(fontsize=8)
    axes[0].set_title("Goal probabilities and arbitration, subject 0 with assistance (Fig. 6.12)")
    paths.append(_save(fig, out / "fig6_12_probabilities.png"))
    # Fig. 6.13: energy per unit length and the reduction box plot.
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 4), gridspec_kw={"width_ratios": [3, 1]})
    idx = np.arange(len(rows))
    a1.bar(idx - 0.2, [r["without"]["energy_per_length"] for r in rows], 0.4, label="without assistance")
    a1.bar(idx + 0.2, [r["with"]["energy_per_length"] for r in rows], 0.4, label="with assistance")
    a1.set_xlabel("subject")
    a1.set_ylabel("energy per path length [J/m]")
    a1.legend(fontsize=8)
    a2.boxplot(summ["reduction_percent"], whis=(0, 100))
    a2.set_ylabel("energy reduction [%]")
    a2.set_title(f"ci95 [{summ['ci95'][0]:.1f}, {summ['ci95'][1]:.1f}] %\np = {summ['wilcoxon_p']:.1e}", fontsize=9)
    fig.suptitle("Expended energy with and without assistance (Fig. 6.13)")
    paths.append(_save(fig, out / "fig6_13_energy.png"))
    return paths


def is_experiment_output(path: str | Path) -> bool:
    """Whether ``path`` is a hands-on experiment's output: its folder or its summary.json."""
    p = Path(path)
    p = p / "summary.json" if p.is_dir() else p
    if p.name != "summary.json" or not p.is_file():
        return False
    import json

    try:
        return "per_subject" in json.loads(p.read_text()).get("assistance", {})
    except (ValueError, AttributeError):
        return False


def replot_experiment(path: str | Path, out: str | Path | None = None) -> list[Path]:
    """Figs. 6.10-6.13 again from an experiment's output (``summary.json`` and subject 0's
    logs beside it), into ``out`` (default: that folder)."""
    import json

    from teleop.common.errors import TeleopError
    from teleop.common.stations.hands_on_experiment import FIRST_LOGS, assist_config_of, load_first

    p = Path(path)
    p = p / "summary.json" if p.is_dir() else p
    summary = json.loads(p.read_text())
    logs = p.parent / FIRST_LOGS
    if not logs.is_file():
        raise TeleopError(f"{logs}: missing (subject 0's logs, written by the experiment beside summary.json)")
    target = Path(out) if out is not None else p.parent
    target.mkdir(parents=True, exist_ok=True)
    summ = summary["assistance"]
    return plot_experiment(load_first(logs), summ["per_subject"], summ, assist_config_of(summary),
                           summary.get("bayes_beta"), target)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
