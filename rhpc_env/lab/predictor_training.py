"""The LSTM packet-loss predictor's training: data, channel, net, train loop, evaluation, save.

Owns everything ``train/predictor.py`` runs (the script only parses its flags and calls
:func:`run`); the inference it trains for is :mod:`rhpc_env.control.predictor`.

Data: the standardized increments x_j(k) that the nodes broadcast on attack-free runs, from
``rhpc_env.lab.trajectories.attack_free_trajectories`` (see :func:`collect`), or synthetic ramps
(:func:`synthetic_trajectories`); every node's stream is one training sequence. Runs are split
into training and held-out runs (never one run on both sides, :func:`split_runs`).

Training (teacher forcing through the simulator's link model, the one copy in
:func:`rhpc_env.cyber.channel.stream`): each step a link
delivers the packet sent tau in [0, max_delay] steps ago unless it is lost (probability
``loss_prob``), and the receiver keeps the freshest packet. Where no newer packet arrived the
model's own prediction is fed back as the value used (and its staleness grows); where one did, the
received (possibly delayed) value is fed. The per-step target is the true next value x_j(k + 1);
the loss is the MSE normalised by the typical one-step change. Both channel settings default to
the configs' ``comm`` section (:func:`channel_settings`). The model is a torch ``LSTMCell`` with
a linear head (:class:`PredictorNet`); its weights go to the numpy inference of
``rhpc_env.control.predictor`` (matches torch to 1e-6).

Report (:func:`evaluate`): held-out RMSE of the one-step estimate against the true value, LSTM
against hold, on the steps without a fresh packet ("lost": the estimate replaces the packet) and
on all steps (where it is the detectors' expected value), run through the shipped numpy
predictors, with the same channel draws for both. :func:`save` writes the weights and the report
(a JSON beside them) atomically (:mod:`rhpc_env.atomic`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from rhpc_env.atomic import atomic_save, atomic_write_bytes
from rhpc_env.config import load_config
from rhpc_env.control.predictor import (
    N_FEATURES,
    HoldPredictor,
    LSTMPredictor,
    LSTMWeights,
    Predictor,
)
from rhpc_env.cyber import channel

LOSS_PROB = 0.1
"""The packet-loss probability without a config to take it from (synthetic data)."""
MAX_DELAY = 2
"""The largest link delay (steps) without a config to take it from (synthetic data)."""

V_STD_FLOOR = 1e-3
D_STD_FLOOR = 1e-5


# --------------------------------------------------------------------------------------------
# Data.


def collect(cfg_names: Sequence[str], seeds: Sequence[int], n_steps: int) -> np.ndarray:
    """(n_runs, n_steps + 1, N, 2) attack-free broadcasts x_j(k), all configs' runs stacked.

    Each config runs its own case-study ramps with the Ornstein-Uhlenbeck fluctuation on top
    (load profile ``ramp+ou``), so that the runs differ in their load as well as their channel.
    """
    from rhpc_env.lab.trajectories import attack_free_trajectories  # the simulator, only here

    parts = []
    for name in cfg_names:
        cfg = load_config(name)
        cfg = dataclasses.replace(cfg, load=dataclasses.replace(cfg.load, profile="ramp+ou"))
        traj = np.asarray(attack_free_trajectories(cfg, list(seeds), n_steps))
        if traj.ndim != 4 or traj.shape[1] != n_steps + 1 or traj.shape[3] != 2:
            raise ValueError(f"{name}: expected (n_runs, {n_steps + 1}, N, 2), got {traj.shape}")
        parts.append(traj)
    if len({p.shape[2] for p in parts}) > 1:
        raise ValueError(f"configs {list(cfg_names)} have different numbers of DGs; train apart")
    return np.concatenate(parts, axis=0)


def synthetic_trajectories(
    n_runs: int, n_steps: int, n_nodes: int = 5, seed: int = 0, dt: float = 0.01
) -> np.ndarray:
    """(n_runs, n_steps + 1, n_nodes, 2) sequences that look like the simulator's broadcasts.

    A common piecewise-linear target per run and dimension (segments of 0.5-2 s, slopes up to
    0.5 /s, some flat) that each node follows through a first-order consensus-like lag
    x(k+1) = x(k) + c (target(k) - x(k)) with its own gain c in [0.1, 0.5]; each node adds its
    own OU noise (stationary std 0.005), a share w in [0, 1] of it unsmoothed (as a GFM's droop
    share of the load noise) and the rest through the lag; some nodes saturate at an upper limit
    (a GFL at its bound).
    """
    rng = np.random.default_rng(seed)
    t_end = n_steps * dt
    times = np.arange(n_steps + 1) * dt
    target = np.zeros((n_runs, n_steps + 1, 2))
    for r in range(n_runs):
        for m in range(2):
            knots, values = [0.0], [0.0]
            while knots[-1] < t_end:
                dur = rng.uniform(0.5, 2.0)
                slope = 0.0 if rng.random() < 0.25 else rng.uniform(-0.5, 0.5)
                knots.append(knots[-1] + dur)
                values.append(values[-1] + slope * dur)
            target[r, :, m] = np.interp(times, knots, values)
    shape = (n_runs, n_nodes, 2)
    gain = rng.uniform(0.1, 0.5, (n_runs, n_nodes, 1))
    direct = rng.uniform(0.0, 1.0, (n_runs, n_nodes, 1))
    theta = rng.uniform(2.0, 10.0, shape)
    sigma = 0.005 * np.sqrt(2.0 * theta)
    upper = np.where(rng.random(shape) < 0.3, rng.uniform(0.05, 0.5, shape), np.inf)
    lagged = np.zeros(shape)
    ou = np.zeros(shape)
    x = np.zeros((n_runs, n_steps + 1, n_nodes, 2))
    noise = rng.standard_normal((n_steps,) + shape) * sigma * math.sqrt(dt)
    for k in range(n_steps):
        ou = ou * (1.0 - theta * dt) + noise[k]
        lagged = lagged + gain * (target[:, k, None, :] + (1.0 - direct) * ou - lagged)
        x[:, k + 1] = np.minimum(lagged + direct * ou, upper)
    return x


def to_streams(data: np.ndarray) -> np.ndarray:
    """(n_runs, T + 1, N, 2) -> (n_runs * N, T + 1, 2): one sequence per node."""
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 4 or data.shape[-1] != 2 or data.shape[1] < 2:
        raise ValueError(f"expected (n_runs, n_steps + 1, N, 2), n_steps >= 1; got {data.shape}")
    if not np.isfinite(data).all():
        raise ValueError("trajectories hold non-finite values")
    return np.ascontiguousarray(data.transpose(0, 2, 1, 3)).reshape(-1, data.shape[1], 2)


def split_runs(
    data: np.ndarray, test_frac: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) by whole runs (at least one on each side; one run: split its nodes)."""
    n = data.shape[0]
    if n == 1:
        k = max(1, int(round(data.shape[2] * (1 - test_frac))))
        if k >= data.shape[2]:
            raise ValueError("one run with one node cannot be split into train and test")
        return data[:, :, :k], data[:, :, k:]
    perm = rng.permutation(n)
    n_test = min(n - 1, max(1, int(round(test_frac * n))))
    return data[np.sort(perm[n_test:])], data[np.sort(perm[:n_test])]


def normalisation(streams: np.ndarray) -> dict[str, np.ndarray]:
    """Input/output scales from training streams (S, T + 1, 2)."""
    diffs = np.diff(streams, axis=1)
    d_std = np.maximum(diffs.std(axis=(0, 1)), D_STD_FLOOR)
    return {
        "v_mean": streams.mean(axis=(0, 1)),
        "v_std": np.maximum(streams.std(axis=(0, 1)), V_STD_FLOOR),
        "d_std": d_std,
        "out_scale": d_std.copy(),
    }


# --------------------------------------------------------------------------------------------
# The torch model (training) and its conversion to the numpy weights (inference).


class PredictorNet(nn.Module):
    """LSTMCell + linear head, the same computation as ``rhpc_env.control.predictor``."""

    def __init__(self, hidden: int, norm: dict[str, np.ndarray], age_max: float = 10.0,
                 input_clip: float = 10.0) -> None:
        super().__init__()
        self.cell = nn.LSTMCell(N_FEATURES, hidden)
        self.head = nn.Linear(hidden, 2)
        for name in ("v_mean", "v_std", "d_std", "out_scale"):
            self.register_buffer(name, torch.as_tensor(np.asarray(norm[name]), dtype=torch.float32))
        self.age_max = float(age_max)
        self.input_clip = float(input_clip)
        with torch.no_grad():  # start as hold (delta = 0), learn the increment from there
            self.head.weight.zero_()
            self.head.bias.zero_()

    def features(self, v: torch.Tensor, d: torch.Tensor, age: torch.Tensor) -> torch.Tensor:
        a = torch.clamp(age, max=self.age_max).unsqueeze(-1) / self.age_max
        u = torch.cat([(v - self.v_mean) / self.v_std, d / self.d_std, a.to(v.dtype)], dim=-1)
        return torch.clamp(u, -self.input_clip, self.input_clip)

    def step(self, v, d, age, hc=None):
        """One step: delta (the predicted increment over v) and the new (h, c)."""
        h, c = self.cell(self.features(v, d, age), hc)
        return self.head(h) * self.out_scale, (h, c)

    def rollout(self, x: torch.Tensor, fresh: torch.Tensor) -> torch.Tensor:
        """x (S, L + 1, 2), fresh (S, L + 1) -> predictions (S, L, 2) of x[:, 1:].

        Step k feeds v(k) = x(k) where fresh, else the prediction made at step k - 1.
        """
        v = last = pred = x[:, 0]
        age = torch.zeros(x.shape[0], dtype=x.dtype)
        hc, preds = None, []
        for k in range(x.shape[1] - 1):
            if k > 0:
                f = fresh[:, k]
                v = torch.where(f.unsqueeze(-1), x[:, k], pred)
                age = torch.where(f, torch.zeros_like(age), age + 1)
            delta, hc = self.step(v, v - last, age, hc)
            pred = v + delta
            preds.append(pred)
            last = v
        return torch.stack(preds, dim=1)


def to_weights(net: PredictorNet) -> LSTMWeights:
    def arr(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().double().numpy().copy()

    return LSTMWeights(
        w_ih=arr(net.cell.weight_ih), w_hh=arr(net.cell.weight_hh), b_ih=arr(net.cell.bias_ih),
        b_hh=arr(net.cell.bias_hh), w_head=arr(net.head.weight), b_head=arr(net.head.bias),
        v_mean=arr(net.v_mean), v_std=arr(net.v_std), d_std=arr(net.d_std),
        out_scale=arr(net.out_scale), age_max=net.age_max, input_clip=net.input_clip,
    )


def from_weights(w: LSTMWeights) -> PredictorNet:
    net = PredictorNet(w.hidden, {k: getattr(w, k) for k in ("v_mean", "v_std", "d_std",
                                                             "out_scale")},
                       age_max=w.age_max, input_clip=w.input_clip)
    with torch.no_grad():
        for param, value in ((net.cell.weight_ih, w.w_ih), (net.cell.weight_hh, w.w_hh),
                             (net.cell.bias_ih, w.b_ih), (net.cell.bias_hh, w.b_hh),
                             (net.head.weight, w.w_head), (net.head.bias, w.b_head)):
            param.copy_(torch.as_tensor(value))
    return net


# --------------------------------------------------------------------------------------------
# Evaluation through the shipped numpy predictors.


def rollout_errors(
    predictor: Predictor, received: np.ndarray, fresh: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """(..., T, 2) errors predict - target for steps 1..T of streams (..., T + 1, 2); a step
    uses the received value where fresh, else the prediction (as the simulator does)."""
    shape = received.shape[:-2]
    state = predictor.init_state(shape, received[..., 0, :])
    errs = np.empty(shape + (received.shape[-2] - 1, 2))
    for k in range(1, received.shape[-2]):
        pred = predictor.predict(state)
        errs[..., k - 1, :] = pred - target[..., k, :]
        used = np.where(fresh[..., k, None], received[..., k, :], pred)
        state = predictor.update(state, used, fresh[..., k])
    return errs


def evaluate(
    weights: LSTMWeights, data: np.ndarray, loss_prob: float = 0.1, seed: int = 0,
    n_masks: int = 4, max_delay: int = 0,
) -> dict[str, float]:
    """Held-out RMSE of lstm and hold against the true current value, on the steps without a
    fresh packet (the estimate fills in) and on all steps (it is the detectors' expected value);
    both predictors see the same channel draws."""
    streams = to_streams(data)
    x = np.broadcast_to(streams, (n_masks,) + streams.shape)
    received, fresh = channel.stream(x, loss_prob, max_delay, np.random.default_rng(seed))
    lost = ~fresh[..., 1:]
    out: dict[str, float] = {}
    for name, pred in (("hold", HoldPredictor()), ("lstm", LSTMPredictor(weights))):
        sq = (rollout_errors(pred, received, fresh, x) ** 2).mean(axis=-1)
        out[f"rmse_{name}_lost"] = float(np.sqrt(sq[lost].mean())) if lost.any() else math.nan
        out[f"rmse_{name}_all"] = float(np.sqrt(sq.mean()))
    out["ratio_lost"] = out["rmse_lstm_lost"] / max(out["rmse_hold_lost"], 1e-300)
    out["ratio_all"] = out["rmse_lstm_all"] / max(out["rmse_hold_all"], 1e-300)
    out["n_lost_steps"] = int(lost.sum())
    out["n_steps_eval"] = int(lost.size)
    return out


# --------------------------------------------------------------------------------------------
# Training.


def train(
    data: np.ndarray,
    *,
    hidden: int = 8,
    epochs: int = 300,
    max_minutes: float = 5.0,
    seed: int = 0,
    loss_prob: float = 0.1,
    max_delay: int = 0,
    window: int = 200,
    batch_size: int = 128,
    lr: float = 1e-2,
    test_frac: float = 0.2,
    threads: int = 2,
    log: Callable[[str], None] = print,
) -> tuple[LSTMWeights, dict]:
    """Train on ``data`` (n_runs, T + 1, N, 2); return the weights and the held-out report."""
    t0 = time.monotonic()
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    train_data, test_data = split_runs(np.asarray(data, dtype=np.float64), test_frac, rng)
    streams = to_streams(train_data)
    n_seq, n_time = streams.shape[0], streams.shape[1]
    window = min(window, n_time - 1)
    norm = normalisation(streams)
    net = PredictorNet(hidden, norm)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    inv_var = torch.as_tensor(1.0 / norm["out_scale"] ** 2, dtype=torch.float32)
    budget_s = max_minutes * 60.0
    epoch, n_batches, last_loss = 0, 0, math.nan
    stop = False
    while epoch < epochs and not stop:
        # Tile every stream into windows from a random phase; shuffle the windows.
        last_start = n_time - 1 - window
        phases = rng.integers(0, min(window, last_start + 1), n_seq)
        starts = [(s, o) for s in range(n_seq) for o in range(phases[s], last_start + 1, window)]
        order = rng.permutation(len(starts))
        total, count = 0.0, 0
        for b in range(0, len(order), batch_size):
            progress = max(epoch / epochs, (time.monotonic() - t0) / budget_s)
            if progress >= 1.0:
                stop = True
                break
            for group in opt.param_groups:
                group["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))
            idx = [starts[i] for i in order[b: b + batch_size]]
            x = np.stack([streams[s, o: o + window + 1] for s, o in idx])
            received, fresh = channel.stream(x, loss_prob, max_delay, rng)
            pred = net.rollout(torch.as_tensor(received, dtype=torch.float32),
                               torch.as_tensor(fresh))
            target = torch.as_tensor(x[:, 1:], dtype=torch.float32)
            loss = (((pred - target) ** 2) * inv_var).mean()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            total, count, n_batches = total + loss.item(), count + 1, n_batches + 1
        epoch += 1
        if count:
            last_loss = total / count
            log(f"epoch {epoch:3d}  loss {last_loss:.4f}  ({time.monotonic() - t0:.0f} s)")
    train_s = time.monotonic() - t0
    weights = to_weights(net)
    report = evaluate(weights, test_data, loss_prob=loss_prob, seed=seed + 1,
                      max_delay=max_delay)
    report.update(
        rmse_hold=report["rmse_hold_lost"], rmse_lstm=report["rmse_lstm_lost"],
        ratio=report["ratio_lost"], beats_hold=bool(report["ratio_lost"] < 1.0),
        n_train=int(n_seq), n_test=int(to_streams(test_data).shape[0]),
        n_runs_train=int(train_data.shape[0]), n_runs_test=int(test_data.shape[0]),
        n_steps=int(n_time - 1), epochs=epoch, batches=n_batches,
        final_loss=None if math.isnan(last_loss) else last_loss,
        seconds=round(train_s, 2), hidden=hidden, loss_prob=loss_prob, max_delay=max_delay,
        window=window, seed=seed,
    )
    return weights, report


def format_report(r: dict) -> str:
    return (
        f"held-out RMSE on lost steps: hold {r['rmse_hold_lost']:.5f}  lstm "
        f"{r['rmse_lstm_lost']:.5f}  ratio {r['ratio_lost']:.3f}\n"
        f"held-out RMSE on all steps:  hold {r['rmse_hold_all']:.5f}  lstm "
        f"{r['rmse_lstm_all']:.5f}  ratio {r['ratio_all']:.3f}\n"
        f"({r['n_train']} training sequences, {r['n_test']} held-out, {r['seconds']:.1f} s)"
    )


# --------------------------------------------------------------------------------------------
# The channel settings, writing, and the whole run.


def channel_settings(configs: Sequence[str] | None, loss_prob: float | None,
                     max_delay: int | None) -> tuple[float, int]:
    """(loss probability, largest delay in steps): the values given, else the largest of the
    ``configs``' ``comm`` section (``configs`` None: synthetic data), else :data:`LOSS_PROB` and
    :data:`MAX_DELAY`."""
    if configs is not None:
        cfgs = [load_config(name) for name in configs]
        if loss_prob is None:
            loss_prob = max(c.comm.loss_prob for c in cfgs)
        if max_delay is None:
            max_delay = max(channel.max_delay_steps(c.comm.tau_max_s, c.dt_s) for c in cfgs)
    return (LOSS_PROB if loss_prob is None else loss_prob,
            MAX_DELAY if max_delay is None else max_delay)


def _write_npz(tmp: str, arrays: dict[str, np.ndarray]) -> None:
    with open(tmp, "wb") as fh:  # a file object: np.savez would append .npz to a name
        np.savez(fh, **arrays)


def save(weights: LSTMWeights, report: dict, out: str | Path) -> tuple[Path, Path]:
    """Write the weights to ``out`` and the report to ``out`` with .json, both atomically."""
    out = Path(out)
    meta = out.with_suffix(".json")
    atomic_save(out, lambda tmp: _write_npz(tmp, weights.to_arrays()), ".tmp")
    atomic_write_bytes(meta, (json.dumps(report, indent=2) + "\n").encode())
    return out, meta


def run(out: str | Path, *, configs: Sequence[str], synthetic: bool, runs: int, steps: int,
        seed: int, loss_prob: float | None, max_delay: int | None,
        log: Callable[[str], None] = print, **train_options: float) -> dict:
    """Collect the data (``runs`` per config, or synthetic ramps), train (:func:`train`, its
    keyword options), save to ``out``; the report."""
    seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(runs)]
    loss_prob, max_delay = channel_settings(None if synthetic else configs, loss_prob, max_delay)
    log(f"channel: loss probability {loss_prob}, delays 0..{max_delay} steps")
    if synthetic:
        data = synthetic_trajectories(runs * len(configs), steps, seed=seed)
    else:
        t = time.monotonic()
        data = collect(configs, seeds, steps)
        log(f"collected {data.shape} in {time.monotonic() - t:.1f} s")
    weights, report = train(data, seed=seed, loss_prob=loss_prob, max_delay=max_delay,
                            log=log, **train_options)
    report["source"] = "synthetic" if synthetic else list(configs)
    written, meta = save(weights, report, out)
    log(format_report(report))
    log(f"wrote {written} and {meta}")
    return report
