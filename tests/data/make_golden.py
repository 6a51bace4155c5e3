"""Record the golden rollouts of the simulator core: ``python tests/data/make_golden.py``.

Writes ``tests/data/golden_core.npz``, which ``tests/test_golden.py`` compares the current
code against. Re-run it only when a change of the simulator's semantics is intended (and say so
in the commit): it freezes what ``sim.step`` computes, so that optimisations can be checked to
change nothing.

Cases: both modes x the four protocols x both predictors with the scripted exponential attack from
``START_S`` (150 steps, batch of seeds [3, 7, 3] with the last an attack-free twin of the first),
quasi-static, plus two cases of the dynamic default, plus variants that reach the other branches:
external injections of 1e12 / 1e20 / +-inf / NaN with per-node sigma, per-member resets (members at
different steps) with per-batch sigma, attention disabled, the literal paper softmax with a GFL
output lag and PCC losses, the replay and covert attacks, the LSTM with a float64 cell, no scripted
attack (external injections only, as for a learned attacker), and batches of 25 and 50 (the LSTM in
more than one chunk; 25 steps, fingerprints only).

Every case passes bit for bit (so far below the test's 1e-9) under each BLAS kernel this
machine can run (``OPENBLAS_CORETYPE`` Haswell, Zen, Sandybridge, Nehalem, Prescott) and
under numpy's baseline SIMD (``NPY_DISABLE_CPU_FEATURES=X86_V3``): no BLAS call and no numpy
SIMD transcendental lies on the simulator's path (the LSTM's and the power flow's arithmetic
are compiled, in a fixed order). Cases such as W-MSR or the median with the hold predictor
amplify a change of 1e-12 in the inputs to O(1) within 150 steps (sorting and alarm
thresholds), so the tolerance could not be loosened to absorb kernel differences: the
arithmetic is made machine-independent instead.

What is stored per case (float64 unless said): for every step k = 1..STEPS and every member a
fingerprint of each field (x, s, ref, p_dg, scores, weights, used, predicted): the projection of
``squash(field)`` on a fixed random vector, where squash = arcsinh with NaN / +inf / -inf mapped
to 1000 / 2000 / -3000, so a fingerprint moves by about the absolute change of an O(1) entry and
the relative change of a huge one; the ``any`` alarms of every step exactly (packed bits); and
the full arrays of every field at the last step. (Full arrays at every step would take ~17 MB.)
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from unittest import mock

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rhpc_env import sim  # noqa: E402
from rhpc_env.config import load_config  # noqa: E402
from rhpc_env.control.predictor import make_predictor  # noqa: E402
from rhpc_env.grid.powerflow import build_feeder  # noqa: E402

PATH = Path(__file__).with_name("golden_core.npz")
# The LSTM weights the rollouts were recorded with (trained on the quasi-static model): the
# recording pins the simulator's code, not the shipped weights, which train/predictor.py redoes.
LSTM_WEIGHTS = Path(__file__).with_name("lstm_golden.npz")
STEPS = 150
START_S = 0.5  # the attack starts at step 50 (dt = 0.01 s)
SEEDS = (3, 7, 3)
ATTACKED = (True, True, False)  # member 2 is member 0's attack-free twin
FIELDS = ("x", "s", "ref", "p_dg", "scores", "weights", "used", "predicted")
MODES = ("islanded", "grid_connected")
PROTOCOLS = ("rhpc", "traditional", "wmsr", "median")
PREDICTORS = ("lstm", "hold")


def _cases() -> dict[str, dict]:
    cases = {
        f"{mode}-{protocol}-{pred}": dict(mode=mode, protocol=protocol, predictor=pred)
        for mode in MODES for protocol in PROTOCOLS for pred in PREDICTORS
    }
    cases["islanded-rhpc-hold-extreme"] = dict(
        mode="islanded", protocol="rhpc", predictor="hold", variant="extreme")
    cases["islanded-rhpc-lstm-extreme"] = dict(
        mode="islanded", protocol="rhpc", predictor="lstm", variant="extreme")
    cases["grid_connected-rhpc-lstm-resets"] = dict(
        mode="grid_connected", protocol="rhpc", predictor="lstm", variant="resets")
    cases["islanded-rhpc-hold-plain"] = dict(
        mode="islanded", protocol="rhpc", predictor="hold", variant="plain")
    cases["grid_connected-rhpc-hold-paper"] = dict(
        mode="grid_connected", protocol="rhpc", predictor="hold", variant="paper")
    cases["islanded-wmsr-hold-replay"] = dict(
        mode="islanded", protocol="wmsr", predictor="hold", attack="replay")
    cases["grid_connected-median-lstm-covert"] = dict(
        mode="grid_connected", protocol="median", predictor="lstm", attack="covert")
    # the LSTM with a float64 cell: its arithmetic is exact to ~1e-15, so these pin the LSTM's
    # logic to 1e-9 where the float32 cell only agrees to float32 rounding across CPUs / kernels
    cases["islanded-rhpc-lstm64"] = dict(mode="islanded", protocol="rhpc", predictor="lstm64")
    cases["grid_connected-traditional-lstm64"] = dict(
        mode="grid_connected", protocol="traditional", predictor="lstm64")
    cases["islanded-rhpc-lstm64-extreme"] = dict(
        mode="islanded", protocol="rhpc", predictor="lstm64", variant="extreme")
    cases["grid_connected-rhpc-lstm64-resets"] = dict(
        mode="grid_connected", protocol="rhpc", predictor="lstm64", variant="resets")
    # no scripted attack: the learned attacker's path (external injections, per-batch sigma)
    cases["islanded-rhpc-lstm-learned"] = dict(
        mode="islanded", protocol="rhpc", predictor="lstm", attack="none", variant="learned")
    cases["grid_connected-wmsr-hold-noattack"] = dict(
        mode="grid_connected", protocol="wmsr", predictor="hold", attack="none")
    # the dynamic (RMS) primary model, the scenarios' default physics, at its own c
    cases["islanded-rhpc-lstm-dynamic"] = dict(
        mode="islanded", protocol="rhpc", predictor="lstm", physics="dynamic")
    cases["grid_connected-wmsr-hold-dynamic"] = dict(
        mode="grid_connected", protocol="wmsr", predictor="hold", physics="dynamic")
    # big batches (fingerprints only): the LSTM in more than one chunk
    cases["islanded-rhpc-hold-batch25"] = dict(
        mode="islanded", protocol="rhpc", predictor="hold", seeds=tuple(range(25)), steps=25,
        last=False)
    cases["grid_connected-rhpc-lstm-batch50"] = dict(
        mode="grid_connected", protocol="rhpc", predictor="lstm", attack="none",
        variant="learned", seeds=tuple(range(50)), steps=25, last=False)
    return cases


CASES = _cases()


def case_config(case: dict):
    """The case's scenario, pinned to what was recorded: quasi-static physics, 600 steps,
    c = 0.3; or (``physics="dynamic"``) the packaged scenario's dynamic model and c."""
    cfg = load_config(case["mode"]).replace(episode_steps=600)
    if case.get("physics", "quasi_static") == "quasi_static":
        cfg = cfg.replace(physics="quasi_static",
                          control=dataclasses.replace(cfg.control, c=0.3))
    control = dataclasses.replace(cfg.control, protocol=case["protocol"])
    comm = cfg.comm
    variant = case.get("variant")
    if variant == "plain":
        control = dataclasses.replace(
            control, attention=dataclasses.replace(control.attention, enabled=False))
    elif variant == "paper":
        control = dataclasses.replace(
            control, gfl_lag_s=0.05,
            attention=dataclasses.replace(control.attention, renormalise=False))
        comm = dataclasses.replace(comm, pcc_loss_prob=0.3)
    attack = case.get("attack", "exponential")
    fdi = dataclasses.replace(cfg.fdi, attack=None if attack == "none" else attack,
                              start_s=START_S)
    return dataclasses.replace(cfg, control=control, comm=comm, fdi=fdi)


_FEEDERS: dict[str, object] = {}


def make_params(case: dict) -> sim.SimParams:
    """``sim.make_params`` with the (pandapower-built, variant-independent) feeder cached."""
    cfg = case_config(case)

    def feeder(c):
        if c.mode not in _FEEDERS:
            _FEEDERS[c.mode] = build_feeder(c)
        return _FEEDERS[c.mode]

    # The LSTM runs on every link, as when the rollouts were recorded (the simulator runs it
    # on the graph's links only; that changes nothing on them, tests/test_predictor.py checks
    # it, and the fingerprint of ``predicted`` covers the links off the graph too).
    pred = case["predictor"]
    if pred in ("lstm", "lstm64"):
        pred = make_predictor("lstm", LSTM_WEIGHTS,
                              dtype=np.float64 if pred == "lstm64" else np.float32)
    with mock.patch.object(sim, "build_feeder", feeder):
        return sim.make_params(cfg, predictor=pred)


def squash(a: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        v = np.arcsinh(np.asarray(a, dtype=float))
    return np.nan_to_num(v, nan=1000.0, posinf=2000.0, neginf=-3000.0)


def fingerprint(name: str, a: np.ndarray) -> np.ndarray:
    """(B,) projection of squash(a) (B, ...) on a fixed random vector of the field ``name``."""
    flat = squash(a).reshape(len(a), -1)
    proj = np.random.default_rng(FIELDS.index(name) + 100).normal(size=flat.shape[1])
    return (flat * proj).sum(axis=1)


def run_case(case: dict) -> dict[str, np.ndarray]:
    """Roll the case out; returns fingerprints (steps, B) per field, ``alarms`` (steps, B,
    bytes) uint8 packed bits and (unless the case says ``last=False``) ``last_<field>`` the full
    arrays of the last step."""
    params = make_params(case)
    seeds = case.get("seeds", SEEDS)
    steps = case.get("steps", STEPS)
    attacked = np.array(ATTACKED if seeds == SEEDS else [i % 3 != 2 for i in range(len(seeds))])
    state = sim.reset(params, sim.rngs_from_seeds(seeds), attacked=attacked)
    b, n = state.batch, params.n
    variant = case.get("variant")
    rng = np.random.default_rng(2024)
    sigma = None
    if variant == "extreme":
        sigma = rng.uniform(0.5, 3.0, size=(b, n, 3))
    elif variant in ("resets", "learned"):
        sigma = rng.uniform(0.5, 3.0, size=(b, 3))
    bad = np.array([1e12, -1e12, 1e20, np.inf, -np.inf, np.nan])
    prints = {f: [] for f in FIELDS}
    alarms = []
    last = {}
    for k in range(1, steps + 1):
        injection = None
        if variant in ("extreme", "learned"):
            injection = rng.normal(0.0, 0.05, size=(b, n, n, 2))
            if variant == "extreme" and k % 10 == 5:
                injection = rng.choice(bad, size=(b, n, n, 2))
        if variant == "resets" and k in (60, 100):
            mask = np.array([k == 60, False, k == 100])
            state = sim.reset_members(params, state, mask, sim.rngs_from_seeds([11 + k]),
                                      attacked=attacked)
        state, info = sim.step(params, state, injection=injection, sigma=sigma)
        values = dict(x=state.x, s=state.s, ref=state.ref, p_dg=info.grid.p_dg_mw,
                      scores=info.scores, weights=info.weights, used=info.used,
                      predicted=info.predicted)
        for f in FIELDS:
            prints[f].append(fingerprint(f, values[f]))
        alarms.append(np.packbits(info.alarms["any"].reshape(b, -1), axis=1))
        if k == steps and case.get("last", True):
            last = {f"last_{f}": np.array(values[f], dtype=float) for f in FIELDS}
    out = {f: np.stack(prints[f]) for f in FIELDS}
    out["alarms"] = np.stack(alarms)
    out.update(last)
    return out


def main() -> None:
    arrays = {}
    for name, case in CASES.items():
        for key, value in run_case(case).items():
            arrays[f"{name}/{key}"] = value
    np.savez_compressed(PATH, **arrays)
    print(f"wrote {PATH} ({PATH.stat().st_size / 1e3:.0f} kB, {len(CASES)} cases)")


if __name__ == "__main__":
    main()
