"""``teleop intent``: data -> train -> eval end to end, the shipped models, and no torch."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from teleop.cli import main


def test_without_torch_the_command_says_how_to_install_it() -> None:
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import teleop.common.intent, teleop.common.intent.assist, teleop.common.stations.hands_on_experiment\n"
        "import teleop.common.stations.hands_on, teleop.common.intent.data\n"
        "from teleop.cli import main\n"
        "sys.exit(main(['intent', 'data', '--out', '/nonexistent']))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "pip install torch==2.13.0" in r.stderr


torch = pytest.importorskip("torch", reason="the 'intent' extra (torch) is not installed")


def test_data_train_eval_end_to_end(tmp_path, capsys) -> None:
    torch.set_num_threads(1)
    d, m, e = tmp_path / "data", tmp_path / "models", tmp_path / "eval"
    assert main(["intent", "data", "--seed", "4", "--n-direct", "30", "--n-change", "30", "--out", str(d)]) == 0
    assert (d / "train.npz").is_file() and (d / "val.json").is_file()
    assert main(["intent", "train", "--data", str(d), "--out", str(m), "--lm-epochs", "2", "--epochs", "3"]) == 0
    for name in ("predictor", "predictor_pos", "srn", "lstm"):
        meta = json.loads((m / f"{name}.json").read_text())
        assert meta["normaliser"]["lo"] and meta["training"]["history"]
    assert main(["intent", "eval", "--models", str(m), "--data", str(d), "--out", str(e)]) == 0
    rep = json.loads((e / "eval.json").read_text())
    assert set(rep["accuracy"]) >= {"srn", "lstm"} and 0 <= rep["accuracy"]["lstm"] <= 1
    assert set(rep["precision"]["lstm"]) == {"G0", "G1", "G2", "G3"} and rep["roc_auc"]["srn"]
    assert rep["predictor_mse"]["predictor"] > 0
    for png in ("prediction.png", "confusion.png", "roc.png", "loss.png"):
        assert (e / png).stat().st_size > 1000
    assert main(["intent", "eval", "--models", str(tmp_path / "none"), "--data", str(d), "--out", str(e)]) == 2


def test_assist_end_to_end(tmp_path) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "assist"
    assert main(["intent", "assist", "--subjects", "2", "--set", "experiment.sequence=['G1', 'N1']",
                 "--set", "experiment.speed=[0.3, 0.35]", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    a = s["assistance"]
    assert a["subjects"] == 2 and len(a["per_subject"]) == 2 and len(a["ci95"]) == 2
    assert 0 < a["wilcoxon_p"] <= 1
    for r in a["per_subject"]:
        for k in ("with", "without"):
            assert r[k]["final_error"] < 0.01 and r[k]["path"] > 0.1  # the subject got to the last target
        assert r["without"]["energy_per_length"] > 0
    for png in ("fig6_10_paths.png", "fig6_11_velocity.png", "fig6_12_probabilities.png", "fig6_13_energy.png"):
        assert (out / png).stat().st_size > 1000
    assert main(["intent", "assist", "--set", "assist.mass=-1", "--out", str(out)]) == 2


def test_shipped_lstm_on_a_fresh_validation_set() -> None:
    """The shipped LSTM on a set generated with a seed not used in training: >= 0.90 (issue 14)."""
    from teleop.common.intent.data import DataSpec, generate
    from teleop.common.intent.models import load_models
    from teleop.common.intent.pipeline import classifier_logp
    from teleop.common.intent.train import accuracy

    torch.set_num_threads(1)
    models = load_models()
    seeds = {json.dumps(models["lstm"].meta["data"]["train_seed"]), json.dumps(models["lstm"].meta["data"]["val_seed"])}
    seed = 20261215
    assert json.dumps(seed) not in seeds
    data = generate(DataSpec(n_direct=150, n_change=150), seed)
    acc = accuracy(classifier_logp(models, "lstm", data), data.label)
    assert acc >= 0.90, f"shipped LSTM accuracy {acc:.4f} on a fresh set"
    assert np.isfinite(acc)
