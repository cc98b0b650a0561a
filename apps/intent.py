"""``teleop intent``: user-intention estimation of thesis chapter 6.

::

    teleop intent data  [--seed N] [--n-direct 500 --n-change 500] --out DIR
    teleop intent train --data DIR --out DIR [--augment N] [--seed N] [--lm-epochs N] [--lm-seconds S]
                        [--epochs N] [--resume] [--only NET ...]
    teleop intent eval  [--models DIR] --data DIR --out DIR
    teleop intent assist [-s FILE] [--set K=V ...] [--subjects N] [--clock lockstep|realtime] --out DIR

``data`` writes ``DIR/train.{npz,json}`` and an independently seeded ``DIR/val.{npz,json}``
(Sec. 6.2.1). ``train`` trains the predictor SRN (Fig. 6.3, Levenberg-Marquardt), its
position-only variant, and the SRN and LSTM classifiers (Fig. 6.5, SGD + momentum), fits
the Bayesian baseline [123], and saves them to ``DIR`` with their normalisation and
metadata. ``eval`` (default models: the shipped ones) writes ``eval.json`` and the plots
``prediction.png`` (Fig. 6.4), ``confusion.png`` / ``roc.png`` (Fig. 6.6) and
``loss.png`` (Fig. 6.7). ``assist`` runs the hands-on shared-control station of Sec. 6.3
(default scenario ``deploy/scenarios/sec6_4_assist.toml``) for simulated subjects with
and without assistance and writes ``summary.json`` and Figs. 6.11-6.13 (``teleop demo -s
FILE`` runs the same experiment).

Needs torch (the ``intent`` extra); without it the command says how to install it.
Exit codes: 0 success, 1 a run failed, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from teleop.common.errors import ConfigError, TeleopError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="intent_command", metavar="STEP", required=True)
    d = sub.add_parser("data", help="generate the training and validation sets (Sec. 6.2.1)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--n-direct", type=int, default=500, help="point-to-point reaches per set")
    d.add_argument("--n-change", type=int, default=500, help="reaches with an on-the-fly goal change per set")
    d.add_argument("--out", required=True, type=Path)
    t = sub.add_parser("train", help="train predictor and classifiers (Sec. 6.2.2-6.2.3)")
    t.add_argument("--data", required=True, type=Path, help="folder with train.npz/json and val.npz/json")
    t.add_argument("--out", required=True, type=Path)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--augment", type=int, default=0, help="extra generated trajectories for the classifiers")
    t.add_argument("--lm-epochs", type=int, default=40)
    t.add_argument("--lm-trajectories", type=int, default=1000)
    t.add_argument("--lm-seconds", type=float, default=None, help="time budget of each LM run [s]")
    t.add_argument("--epochs", type=int, default=150, help="classifier epochs at most")
    t.add_argument("--lstm-hidden", type=int, default=25)
    t.add_argument("--srn-hidden", type=int, default=25)
    t.add_argument("--resume", action="store_true", help="start from the weights in --out (warm restart)")
    t.add_argument("--augment-seed", type=int, default=99, help="salt of the extra trajectories' seed")
    t.add_argument("--lr-lstm", type=float, default=0.5)
    t.add_argument("--only", nargs="+", choices=["predictor", "predictor_pos", "srn", "lstm"], default=None,
                   help="train only these; the others are loaded from --out (the classifiers need the predictor)")
    e = sub.add_parser("eval", help="evaluate models on a set: eval.json and Figs. 6.4, 6.6-6.7")
    e.add_argument("--models", type=Path, default=None, help="model folder (default: the shipped models)")
    e.add_argument("--data", required=True, type=Path, help="folder with val.npz/json (or a .npz file)")
    e.add_argument("--out", required=True, type=Path)
    a = sub.add_parser("assist", help="hands-on shared control with assistance (Sec. 6.3-6.4)")
    a.add_argument("-s", "--scenario", type=Path, default=None)
    a.add_argument("--set", action="append", default=[], metavar="K=V", help="override a scenario key")
    a.add_argument("--subjects", type=int, default=None, help="number of simulated subjects (overrides the file)")
    a.add_argument("--models", type=Path, default=None)
    a.add_argument("--out", required=True, type=Path)
    a.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep (default, reproducible) or every tick paced to the wall clock")


def run(args: argparse.Namespace) -> int:
    try:
        from teleop.common.intent._torch import require_torch

        require_torch()
    except TeleopError as exc:
        print(f"teleop intent: {exc}", file=sys.stderr)
        return 2
    try:
        return {"data": _data, "train": _train, "eval": _eval, "assist": _assist}[args.intent_command](args)
    except ConfigError as exc:
        print(f"teleop intent {args.intent_command}: {exc}", file=sys.stderr)
        return 2


def _data(args: argparse.Namespace) -> int:
    from teleop.common.intent.data import DataSpec, generate_pair

    spec = DataSpec(n_direct=args.n_direct, n_change=args.n_change)
    tr, va = generate_pair(spec, args.seed)
    tr.save(args.out, "train")
    va.save(args.out, "val")
    print(f"wrote {args.out}/train.npz ({len(tr)} trajectories, {int(tr.mask.sum())} samples) and "
          f"{args.out}/val.npz ({len(va)}), seed {args.seed}")
    return 0


def _set_path(d: Path, name: str) -> Path:
    if d.suffix in (".npz", ".json"):
        return d
    return d / f"{name}.npz"


def _train(args: argparse.Namespace) -> int:
    from teleop.common.intent.data import load_data
    from teleop.common.intent.pipeline import TrainOptions, train_all

    tr, va = load_data(_set_path(args.data, "train")), load_data(_set_path(args.data, "val"))
    opts = TrainOptions(seed=args.seed, augment=args.augment, lm_epochs=args.lm_epochs,
                        lm_trajectories=args.lm_trajectories, lm_seconds=args.lm_seconds, classifier_epochs=args.epochs,
                        lstm_hidden=args.lstm_hidden, srn_hidden=args.srn_hidden,
                        resume=args.resume, augment_seed=args.augment_seed, lr_lstm=args.lr_lstm,
                        **({'networks': tuple(args.only)} if args.only else {}))
    summary = train_all(tr, va, args.out, opts, log=lambda s: print(s, flush=True))
    print(json.dumps(summary, indent=1))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from teleop.common.intent.data import load_data
    from teleop.common.intent.models import SHIPPED, load_models
    from teleop.common.intent.pipeline import evaluate

    from .intent_plots import plot_all

    mdir = SHIPPED if args.models is None else args.models
    models = load_models(mdir)
    data = load_data(_set_path(args.data, "val"))
    bayes = mdir / "bayes.json"
    beta = json.loads(bayes.read_text())["beta"] if bayes.is_file() else None
    report, arrays = evaluate(models, data, beta)
    report["models"] = str(mdir)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "eval.json").write_text(json.dumps(report, indent=1))
    plots = plot_all(models, data, report, arrays, args.out)
    acc = report["accuracy"]
    print("accuracy: " + ", ".join(f"{k} {v:.4f}" for k, v in acc.items()) + "  (thesis Table 6.1: SRN 0.75-0.80, LSTM 0.91-0.92)")
    print("predictor MSE (normalised): " + ", ".join(f"{k} {v:.2e}" for k, v in report["predictor_mse"].items())
          + "  (thesis: 2.9e-6 / 1.2e-5 position only)")
    if report.get("oracle_accuracy") is not None:
        print(f"oracle bounds on this set: accuracy <= {report['oracle_accuracy']:.4f} for any classifier; "
              + ", ".join(f"{k} MSE >= {d['oracle_floor']['per_element']:.2e}"
                          for k, d in report["predictor_mse_detail"].items() if d.get("oracle_floor")))
    print(f"wrote {args.out}/eval.json and " + ", ".join(p.name for p in plots))
    return 0


def _assist(args: argparse.Namespace) -> int:
    from teleop.common.stations.hands_on_experiment import run_experiment

    from .intent_plots import plot_experiment

    run_experiment(args.scenario, args.set, args.out, subjects=args.subjects, models=args.models,
                   log=lambda s: print(s, flush=True), plot=plot_experiment, clock=args.clock)
    return 0
