"""Networks of Sec. 6.2: training converges on a small set, saved models reload exactly."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the 'intent' extra (torch) is not installed")

from teleop.common.intent.bayes import bayes_log_posterior, fit_beta  # noqa: E402
from teleop.common.intent.data import DataSpec, generate_pair  # noqa: E402
from teleop.common.intent.metrics import classification_report, roc_auc  # noqa: E402
from teleop.common.intent.models import IntentEstimator, load_model, save_model  # noqa: E402
from teleop.common.intent.nets import ClassifierLSTM, ClassifierSRN, PredictorSRN  # noqa: E402
from teleop.common.intent.train import (  # noqa: E402
    classifier_inputs,
    fit_normaliser,
    predictor_io,
    train_classifier,
    train_predictor_lm,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def small():
    tr, va = generate_pair(DataSpec(n_direct=60, n_change=60), 21)
    return tr, va, fit_normaliser(tr)


def test_lm_training_converges_and_beats_a_constant_prediction(small) -> None:
    tr, va, norm = small
    torch.manual_seed(0)
    net = PredictorSRN()
    res = train_predictor_lm(net, predictor_io(tr, norm), predictor_io(va, norm), max_epochs=8, truncate=5)
    val = res.history["val_mse"]
    assert val[-1] < 0.05 * val[0]
    assert all(b <= a for a, b in zip(res.history["train_mse"], res.history["train_mse"][1:]))  # LM only accepts descents
    # Better than "no motion" (predict the current measured state) on the validation set.
    x, y, m = predictor_io(va, norm)
    hold = np.mean((x - y)[m] ** 2)
    assert min(val) < hold


def test_lm_stops_at_its_time_budget(small) -> None:
    tr, va, norm = small
    torch.manual_seed(0)
    sub = tr.subset(slice(0, 10))
    res = train_predictor_lm(PredictorSRN(), predictor_io(sub, norm), predictor_io(va, norm), max_epochs=50,
                             max_seconds=0.0)
    assert res.epochs == 1 and res.stopped.startswith("time budget")


def test_position_only_predictor_has_one_hidden_layer_of_12() -> None:
    net = PredictorSRN(hidden=12, use_velocity=False)
    y, s = net(torch.zeros(2, 5, 6, dtype=torch.float32))
    assert y.shape == (2, 5, 6) and s.shape == (2, 12)
    # Velocity input has no effect on it.
    x = torch.randn(1, 4, 6)
    x2 = x.clone()
    x2[..., 3:] += 1.0
    torch.testing.assert_close(net(x)[0], net(x2)[0])


@pytest.mark.parametrize("make,lr", [(lambda: ClassifierSRN(12, 25, 4), 0.1), (lambda: ClassifierLSTM(12, 16, 4), 0.5)])
def test_classifier_training_reduces_the_cross_entropy(small, make, lr) -> None:
    tr, va, norm = small
    torch.manual_seed(0)
    xt, xv = classifier_inputs(tr, norm, None), classifier_inputs(va, norm, None)
    net = make()
    res = train_classifier(net, (xt, tr.label.astype(np.int64)), (xv, va.label.astype(np.int64)), epochs=25, lr=lr)
    h = res.history["train_loss"]
    assert h[-1] < 0.85 * h[0]
    assert max(res.history["val_accuracy"]) > 0.4  # chance is about 0.25


def test_saved_models_reload_to_identical_outputs(small, tmp_path) -> None:
    tr, va, norm = small
    torch.manual_seed(1)
    pred, srn, lstm = PredictorSRN().double(), ClassifierSRN(), ClassifierLSTM()
    x = classifier_inputs(va, norm, pred)
    for net, name in ((pred, "predictor"), (srn, "srn"), (lstm, "lstm")):
        save_model(net, tmp_path / name, norm, {"note": name})
        back = load_model(tmp_path / f"{name}.npz")
        assert back.meta["note"] == name and back.kind
        np.testing.assert_array_equal(back.normaliser.lo, norm.lo)
        inp = x[..., :6] if name == "predictor" else x
        dt = torch.float64 if name == "predictor" else torch.float32
        with torch.no_grad():
            a = net.to(dt)(torch.as_tensor(inp, dtype=dt))[0]
            b = back.net(torch.as_tensor(inp, dtype=dt))[0]
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_classifier_input_standardisation_is_saved_and_old_files_load(small, tmp_path) -> None:
    tr, va, norm = small
    x = classifier_inputs(va, norm, None)
    mean, std = x[va.mask].mean(0), x[va.mask].std(0)
    torch.manual_seed(3)
    net = ClassifierLSTM(12, 8, 4)
    xt = torch.as_tensor(x, dtype=torch.float32)
    with torch.no_grad():
        raw = net(xt)[0]
        net.standardise(mean, std)
        std_out = net(xt)[0]
        # the same as the unstandardised network on standardised inputs
        ref = ClassifierLSTM(12, 8, 4)
        ref.load_state_dict({**net.state_dict(), "in_shift": torch.zeros(12), "in_scale": torch.ones(12)})
        expect = ref(torch.as_tensor((x - mean) / np.where(std < 1e-6, 1, std), dtype=torch.float32))[0]
    assert not torch.allclose(raw, std_out)
    torch.testing.assert_close(std_out, expect, rtol=1e-5, atol=1e-5)
    save_model(net, tmp_path / "c", norm)
    back = load_model(tmp_path / "c")
    torch.testing.assert_close(back.net.in_scale, net.in_scale, rtol=0, atol=0)
    # a weights file written before the buffers existed loads as the identity standardisation
    with np.load(tmp_path / "c.npz") as z:
        np.savez(tmp_path / "c.npz", **{k: z[k] for k in z.files if not k.startswith("in_")})
    old = load_model(tmp_path / "c")
    assert float(old.net.in_scale.sum()) == 12 and float(old.net.in_shift.abs().sum()) == 0


def test_online_estimator_matches_the_batch_run(small, tmp_path) -> None:
    tr, va, norm = small
    torch.manual_seed(2)
    save_model(PredictorSRN().double(), tmp_path / "p", norm)
    save_model(ClassifierLSTM(), tmp_path / "c", norm)
    p, c = load_model(tmp_path / "p"), load_model(tmp_path / "c")
    est = IntentEstimator(p, c)
    i, n = 0, int(va.length[0])
    online = np.array([est.step(va.pos[i, k], va.vel[i, k]).probabilities for k in range(n)])
    x = classifier_inputs(va.subset(slice(0, 1)), norm, p.net)
    with torch.no_grad():
        batch = np.exp(c.net(torch.as_tensor(x, dtype=torch.float32))[0].numpy()[0, :n])
    np.testing.assert_allclose(online, batch, atol=1e-5)


def test_bayes_baseline_and_metrics(small) -> None:
    tr, va, _ = small
    beta = fit_beta(tr.pos, tr.label, tr.goals)
    lp = bayes_log_posterior(va.pos, va.goals, beta)
    np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0)
    np.testing.assert_allclose(np.exp(lp[:, 0]), 0.25)  # at the start all goals are equally likely
    rep = classification_report(lp, va.label)
    assert rep["accuracy"] > 0.3 and sum(map(sum, rep["confusion"])) == rep["samples"]
    assert roc_auc(np.array([0.1, 0.9, 0.8, 0.2]), np.array([0, 1, 1, 0])) == 1.0
    assert roc_auc(np.array([0.9, 0.1]), np.array([0, 1])) == 0.0
