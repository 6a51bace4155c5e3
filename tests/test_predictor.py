"""Packet-loss predictors: hold, the numpy LSTM against its torch twin, robustness, training."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rhpc_env.control import predictor as P
from rhpc_env.control.predictor import (
    HoldPredictor,
    LSTMPredictor,
    PredictorError,
    make_predictor,
)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tp():
    """The predictor's training library (rhpc_env.lab.predictor_training)."""
    from rhpc_env.lab import predictor_training

    return predictor_training


@pytest.fixture(scope="module")
def script():
    """train/predictor.py, imported as a module (it is a script, not a package)."""
    path = ROOT / "train" / "predictor.py"
    spec = importlib.util.spec_from_file_location("train_predictor", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_predictor"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def trained(tp):
    """A tiny LSTM trained for 30 epochs (~3 s) on synthetic ramps, and its held-out report.
    The time cap is far above the run: ``train`` paces its learning rate by the larger of the
    epochs' and the cap's fraction used, so a cap of 1 min changed the schedule (and failed the
    ramp test) on a loaded machine."""
    data = tp.synthetic_trajectories(16, 300, seed=11)
    return tp.train(data, hidden=8, epochs=30, max_minutes=10.0, seed=0, window=100,
                    log=lambda s: None)


def random_net(tp, hidden=8, seed=0):
    """A PredictorNet with random (non-zero head) weights and plausible normalisation."""
    torch.manual_seed(seed)
    norm = {"v_mean": np.array([0.05, -0.02]), "v_std": np.array([0.3, 0.2]),
            "d_std": np.array([0.003, 0.002]), "out_scale": np.array([0.004, 0.0025])}
    net = tp.PredictorNet(hidden, norm)
    with torch.no_grad():
        for p in net.parameters():
            p.uniform_(-0.8, 0.8)
    return net


def random_walks(rng, shape, n_steps):
    """(n_steps + 1,) + shape + (2,) random walks of plausible size, plus Bernoulli loss flags."""
    x = np.cumsum(rng.normal(0.0, 0.004, (n_steps + 1,) + shape + (2,)), axis=0) + 0.1
    fresh = rng.random((n_steps + 1,) + shape) >= 0.1
    fresh[0] = True
    return x, fresh


def run(pred, x, fresh):
    """Predictions for steps 1..T (lost steps use the prediction), and the final state."""
    state = pred.init_state(x.shape[1:-1], x[0])
    out = []
    for k in range(1, len(x)):
        p = pred.predict(state)
        out.append(p)
        state = pred.update(state, np.where(fresh[k][..., None], x[k], p), fresh[k])
    return np.stack(out), state


@pytest.mark.parametrize("np_dtype,tol", [(np.float64, 1e-12), (np.float32, 1e-6)])
def test_numpy_matches_torch_step_by_step(tp, np_dtype, tol):
    """Same weights, same random sequence with losses: the numpy inference agrees with the torch
    module (in double, the exact reference) at every step: float64 to 1e-12, float32 to 1e-6.
    (torch itself in float32 rounds the values, e.g. 40 * 6e-8 = 2.4e-6, so it is no reference.)"""
    dtype = torch.float64
    net = random_net(tp).to(dtype)
    weights = tp.to_weights(net)
    lstm = LSTMPredictor(weights, dtype=np_dtype)
    rng = np.random.default_rng(1)
    x, fresh = random_walks(rng, (7,), 120)
    x[60, 3] = [5.0, -40.0]  # exercises the input clip on both sides
    preds, _ = run(lstm, x, fresh)
    # torch, one cell step at a time with the same feedback rule; compare h, c and predictions
    state = lstm.init_state((7,), x[0])
    xt = torch.as_tensor(x, dtype=dtype)
    v = last = xt[0]
    age = torch.zeros(7, dtype=dtype)
    delta, hc = net.step(v, v - last, age)
    worst = 0.0
    with torch.no_grad():
        for k in range(1, len(x)):
            pred_t = v + delta
            worst = max(worst, np.abs(pred_t.numpy() - preds[k - 1]).max())
            np.testing.assert_allclose(state.h, hc[0].numpy(), atol=tol, rtol=0)
            np.testing.assert_allclose(state.c, hc[1].numpy(), atol=tol, rtol=0)
            f = torch.as_tensor(fresh[k])
            last = v
            v = torch.where(f[:, None], xt[k], pred_t)
            age = torch.where(f, torch.zeros_like(age), age + 1)
            delta, hc = net.step(v, v - last, age, hc)
            used = np.where(fresh[k][:, None], x[k], lstm.predict(state))
            state = lstm.update(state, used, fresh[k])
    assert worst < tol
    # and the training rollout (teacher forcing with the loss mask) gives the same predictions
    with torch.no_grad():
        roll = net.rollout(xt.permute(1, 0, 2), torch.as_tensor(fresh.T)).numpy()
    assert np.abs(roll.transpose(1, 0, 2) - preds).max() < tol


def test_weights_roundtrip_torch_and_npz(tp, tmp_path):
    net = random_net(tp, hidden=5)
    w = tp.to_weights(net)
    back = tp.to_weights(tp.from_weights(w))
    for name in ("w_ih", "w_hh", "b_ih", "b_hh", "w_head", "b_head", "v_std", "out_scale"):
        np.testing.assert_array_equal(getattr(w, name), getattr(back, name))
    path = tmp_path / "w.npz"
    w.save(path)
    lstm = make_predictor("lstm", weights_path=path)
    assert isinstance(lstm, LSTMPredictor) and lstm.weights.hidden == 5
    np.testing.assert_array_equal(lstm.weights.w_hh, w.w_hh)


def test_hold_predicts_last_value():
    hold = make_predictor("hold")
    rng = np.random.default_rng(2)
    x, fresh = random_walks(rng, (3, 5, 5), 40)
    preds, state = run(hold, x, fresh)
    used = x[0]
    for k in range(1, len(x)):
        np.testing.assert_array_equal(preds[k - 1], used)
        used = np.where(fresh[k][..., None], x[k], used)
    np.testing.assert_array_equal(hold.predict(state), used)


@pytest.mark.parametrize("kind", ["hold", "lstm"])
def test_stateful_lost_uses_prediction_fresh_overrides(tp, kind):
    pred = HoldPredictor() if kind == "hold" else LSTMPredictor(tp.to_weights(random_net(tp)))
    shape = (2, 3)
    s0 = pred.init_state(shape, np.full(shape + (2,), 0.2))
    assert pred.predict(s0).shape == shape + (2,) and (s0.age == 0).all()
    snapshot = {k: np.copy(getattr(s0, k)) for k in ("last", "pred", "age")}
    # step 1: link (0, 0) lost -> the value used there is the prediction; others get 0.3
    fresh = np.ones(shape, dtype=bool)
    fresh[0, 0] = False
    p1 = pred.predict(s0)
    used = np.where(fresh[..., None], 0.3, p1)
    s1 = pred.update(s0, used, fresh)
    np.testing.assert_array_equal(s1.last[0, 0], p1[0, 0])
    np.testing.assert_array_equal(s1.last[1, 2], [0.3, 0.3])
    assert s1.age[0, 0] == 1 and s1.age[1, 2] == 0
    s2 = pred.update(s1, np.where(fresh[..., None], 0.3, pred.predict(s1)), fresh)
    assert s2.age[0, 0] == 2
    # a fresh packet overrides the prediction and resets the staleness
    s3 = pred.update(s2, np.full(shape + (2,), 0.7), np.ones(shape, dtype=bool))
    np.testing.assert_array_equal(s3.last, 0.7)
    assert (s3.age == 0).all()
    # states are not mutated by update
    for k, v in snapshot.items():
        np.testing.assert_array_equal(getattr(s0, k), v)
    with pytest.raises(ValueError):
        pred.predict(s3)[0, 0, 0] = 1.0  # the estimate is a read-only view of the state


def test_lstm_extrapolates_a_ramp(trained):
    """Trained briefly on ramps, the LSTM follows a clean ramp through a burst of losses."""
    lstm = LSTMPredictor(trained[0])
    x = (np.arange(201) * 0.004)[:, None, None] * np.array([1.0, 0.5])  # slope 0.4 /s
    fresh = np.ones((201, 1), dtype=bool)
    fresh[150:155] = False
    preds, _ = run(lstm, x, fresh)
    err_lstm = np.abs(preds[149:154] - x[150:155]).max()
    err_hold = np.abs(x[149] - x[150:155]).max()
    assert err_lstm < 0.85 * err_hold  # ~0.78 after 3 s; ~0.07 after the 60 s of the script


@pytest.mark.parametrize("kind", ["hold", "lstm"])
def test_huge_and_nonfinite_inputs_stay_finite(tp, kind):
    pred = HoldPredictor() if kind == "hold" else LSTMPredictor(tp.to_weights(random_net(tp)))
    shape = (4, 5, 5)
    bad = np.array([1e12, -1e12, np.inf, -np.inf, np.nan, 1e300])
    state = pred.init_state(shape, np.full(shape + (2,), np.inf))
    rng = np.random.default_rng(3)
    for _ in range(30):
        value = rng.choice(bad, size=shape + (2,))
        value[0] = rng.normal(0, 0.1, (5, 5, 2))  # a clean batch member beside the attacked ones
        fresh = rng.random(shape) > 0.3
        p = pred.predict(state)
        assert np.isfinite(p).all()
        state = pred.update(state, np.where(fresh[..., None], value, p), fresh)
        for arr in (state.last, state.pred, state.h, state.c):
            assert arr is None or np.isfinite(arr).all()
    assert np.abs(pred.predict(state)).max() <= 2 * P.VALUE_LIMIT
    if kind == "lstm":  # a huge value is carried through (hold-like), not wrapped or reset
        s = pred.update(state, np.full(shape + (2,), 1e12), np.ones(shape, dtype=bool))
        assert np.allclose(pred.predict(s), 1e12, rtol=1e-9)


def test_batched_shapes_and_batch_invariance(tp):
    """(B, N, N) links: same predictions per member whether run alone or inside the batch."""
    lstm = LSTMPredictor(tp.to_weights(random_net(tp, hidden=8)))
    rng = np.random.default_rng(4)
    x, fresh = random_walks(rng, (6, 5, 5), 60)
    full, state = run(lstm, x, fresh)
    assert full.shape == (60, 6, 5, 5, 2) and state.h.shape == (6, 5, 5, 8)
    for b in (0, 3, 5):
        alone, _ = run(lstm, x[:, b: b + 1], fresh[:, b: b + 1])
        np.testing.assert_allclose(alone[:, 0], full[:, b], atol=1e-9, rtol=0)


def test_links_mask_keeps_the_masked_links_bit_for_bit_and_holds_elsewhere(tp):
    """``links``: the recurrence on the masked links is the unmasked one exactly (chunks of
    other widths included: 9 x 1,024 links is the width the chunking avoids); elsewhere the
    estimate is the last value used and h = c = 0; a mask that does not fit raises."""
    weights = tp.to_weights(random_net(tp, hidden=8))
    rng = np.random.default_rng(6)
    adj = rng.random((5, 5)) < 0.7
    np.fill_diagonal(adj, False)
    for batch in (3, 512):
        x, fresh = random_walks(rng, (batch, 5, 5), 12)
        full, full_state = run(LSTMPredictor(weights), x, fresh)
        masked, state = run(LSTMPredictor(weights, links=adj), x, fresh)
        on = np.broadcast_to(adj, (batch, 5, 5))
        np.testing.assert_array_equal(masked[:, on], full[:, on])
        np.testing.assert_array_equal(state.h[on], full_state.h[on])
        np.testing.assert_array_equal(state.c[on], full_state.c[on])
        # hold: the estimate of step k + 1 is the value used at step k
        used = np.where(fresh[1:-1, ..., None], x[1:-1], masked[:-1])
        np.testing.assert_array_equal(masked[1:][:, ~on], used[:, ~on])
        assert not state.h[~on].any() and not state.c[~on].any()
    with pytest.raises(ValueError, match="links mask"):
        LSTMPredictor(weights, links=adj).init_state((2, 4, 4), np.zeros((2, 4, 4, 2)))


def test_state_where_resets_some_members(tp):
    lstm = LSTMPredictor(tp.to_weights(random_net(tp)))
    rng = np.random.default_rng(5)
    x, fresh = random_walks(rng, (3, 5, 5), 20)
    _, state = run(lstm, x, fresh)
    reset = lstm.init_state((3, 5, 5), np.zeros((3, 5, 5, 2)))
    mask = np.array([False, True, False])
    merged = state.where(mask, reset)
    np.testing.assert_array_equal(merged.h[1], reset.h[1])
    np.testing.assert_array_equal(merged.pred[0], state.pred[0])
    np.testing.assert_array_equal(merged.age[2], state.age[2])
    nxt = lstm.update(merged, np.zeros((3, 5, 5, 2)), np.ones((3, 5, 5), dtype=bool))
    assert np.isfinite(nxt.pred).all()


def test_missing_weights_raise_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(P, "DEFAULT_WEIGHTS", tmp_path / "lstm_predictor.npz")
    with pytest.raises(PredictorError, match=r"python train/predictor\.py"):
        make_predictor("lstm")
    with pytest.raises(ValueError, match="unknown predictor"):
        make_predictor("kalman")
    assert isinstance(make_predictor("hold"), HoldPredictor)


def test_malformed_weights_raise_clear_error(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, format_version=np.asarray(P.FORMAT_VERSION), w_ih=np.zeros((3, 3)))
    with pytest.raises(PredictorError, match="lack"):
        make_predictor("lstm", weights_path=path)


def test_trained_lstm_beats_hold_on_held_out_ramps(tp, trained):
    weights, report = trained
    assert report["n_runs_test"] >= 1 and report["n_train"] == report["n_runs_train"] * 5
    assert report["ratio_lost"] < 1.0 and report["ratio_all"] < 1.0
    # and on runs drawn from another seed altogether
    fresh_runs = tp.synthetic_trajectories(6, 300, seed=99)
    again = tp.evaluate(weights, fresh_runs, loss_prob=0.1, seed=7)
    assert again["rmse_lstm_lost"] < again["rmse_hold_lost"]
    assert again["rmse_lstm_all"] < again["rmse_hold_all"]


def test_training_script_smoke(script, tmp_path, capsys):
    out = tmp_path / "sub" / "lstm.npz"
    rc = script.main(["--synthetic", "--out", str(out), "--runs", "3", "--steps", "120",
                  "--max-minutes", "0.02", "--epochs", "3", "--window", "60", "--seed", "1"])
    assert rc == 0 and out.is_file()
    report = json.loads(out.with_suffix(".json").read_text())
    for key in ("rmse_hold", "rmse_lstm", "ratio", "n_train", "seconds", "ratio_all"):
        assert key in report
    assert report["source"] == "synthetic"
    assert not list(out.parent.glob(".*tmp"))  # atomic write left no temp files
    lstm = make_predictor("lstm", weights_path=out)
    state = lstm.init_state((2, 5, 5), 0.0)
    assert lstm.predict(state).shape == (2, 5, 5, 2)
    assert "ratio" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # synthetic weights must not overwrite the shipped file
        script.main(["--synthetic"])


def test_training_channel_is_the_simulator_link_model(tp):
    """The training's channel is the simulator's (rhpc_env.cyber.channel.stream): delays 0..D
    with the freshest-packet rule; with D = 0 it is the plain loss mask, a lost step holding the
    last fresh value."""
    from rhpc_env.cyber import channel

    assert tp.channel is channel
    rng = np.random.default_rng(6)
    x = np.cumsum(rng.normal(0, 0.01, (40, 301, 2)), axis=1)
    received, fresh = channel.stream(x, 0.1, 0, np.random.default_rng(1))
    assert np.array_equal(received[fresh], x[fresh]) and fresh[:, 0].all()  # no delay
    held = np.maximum.accumulate(np.where(fresh, np.arange(301), 0), axis=1)  # last fresh step
    assert np.array_equal(received, np.take_along_axis(x, held[..., None], axis=1))
    assert abs(1 - fresh[:, 1:].mean() - 0.1) < 0.01
    received, fresh = channel.stream(x, 0.1, 2, np.random.default_rng(1))
    # the held value is always some x(s) with s <= k, and its send step never goes back
    k = np.arange(301)
    match = (received[:, :, None, :] == x[:, None, :, :]).all(-1)  # (S, k, s)
    sent = np.where(match & (k[None, None, :] <= k[None, :, None]), k[None, None, :], -1).max(-1)
    assert (sent >= 0).all() and (np.diff(sent, axis=1) >= 0).all()
    assert (k - sent <= 2 + np.cumsum(~fresh, axis=1)).all()
    assert 0.5 < fresh[:, 1:].mean() < 0.7  # losses plus out-of-order (stale) deliveries


def test_collect_stacks_simulator_runs(tp, monkeypatch):
    """collect() calls lab.trajectories.attack_free_trajectories per config, stacks the runs."""
    import types

    calls = []

    def fake(cfg, seeds, n_steps):
        calls.append((cfg.mode, tuple(seeds), n_steps))
        return np.zeros((len(seeds), n_steps + 1, cfg.n_dg, 2))

    monkeypatch.setitem(sys.modules, "rhpc_env.lab.trajectories",
                        types.SimpleNamespace(attack_free_trajectories=fake))
    data = tp.collect(["islanded", "grid_connected"], [1, 2], 10)
    assert data.shape == (4, 11, 5, 2)
    assert [c[0] for c in calls] == ["islanded", "grid_connected"]
