"""The paper's stability guarantee (Lemma 2, Theorem 1) checked against recorded trajectories.

The paper (Section "Stability Analysis") writes the synchronisation error E(k) = X(k) - 1 (x) ref(k)
as E(k+1) = W(k) E(k) + Delta(k) over the *essential* nodes, bounds the attack residual through
the attention weights (Lemma 2, ||Phi_att|| <= xi_att) and concludes ||E(k)|| <= mu = Xi / (1 - rho)
for k past some K* (Theorem 1, rho = sup of the spectral radius of the essential matrices, Xi =
sup ||Delta||). This module rebuilds that argument from a run, step by step, and says where it
holds, where it is vacuous and where it is wrong.

**The split** (:func:`split`). Per step k and dimension m (P, Q; the update is separable), with
c the step size, b_i the pinning gain, w_ij the consensus weights the protocol applied
(``StepInfo.weights``; a row with no candidate uses x_i itself, a self weight of 1 here), the
pre-projection value of node i is (eqs. ctrl_gfl, ctrl_gfm)

    v_i = (1 - c) x_i + c sum_j w_ij x~_ij + c b_i (ref - x_i),

its law's output u_i = Proj_X_i(v_i) (RHPC GFL), v_i + (s_i - x_i) (traditional GFL: its
wound-up state s integrates the error), v_i (GFM), and x_i(k+1) = s_i(k+1) + pi_i, pi_i the
*physical share*: a GFM's measured increment minus its setpoint (under ``physics: dynamic`` its
filtered P_m, where the network's response enters; DESIGN.md 2b), a GFL's output clip or lag
(quasi-static, or ``control.gfl_x: measured``) or 0 (dynamic: a GFL's x is its command). The
essential set ess(k) holds the GFMs and the unsaturated GFLs: under RHPC (and W-MSR, median)
those whose projection is inactive at step k (|u_i - v_i| <= ``SAT_TOL``, the paper's reading);
under the traditional rule, which has no projection, those whose command s_i stays inside its
box X_i at k and k + 1 (a wound-up or clipped GFL is saturated, as in
:attr:`rhpc_env.lab.studies.CaseRun.saturated`). With P(k) the 0/1 diagonal of ess(k) and E_ess(k) =
P(k) E(k),

    E_ess(k+1) = P(k+1) M_ess(k) E_ess(k) + Delta(k)        (exact),
    M_ess(k)_ij = P_i P_j (c w_ij + [i = j] (1 - c - c b_i)),

Delta(k) = P(k+1) P(k) (saturated + comm + prediction + prediction_attacked + attack + drift +
deficit + physical + projection) + entering, the named parts (:data:`PARTS`):

* ``saturated``: c sum_{j not in ess(k)} w_ij e_j(k), the pull of saturated neighbours;
* ``comm``: c sum_{j fresh} w_ij (x_j(k - tau) - x_j(k)), the delay's staleness;
* ``prediction`` / ``prediction_attacked``: c sum_{j lost} w_ij (x^_j - x_j(k)), the predictor's
  error on honest / on compromised links (there the predictor's input carries earlier injections:
  the attack reaches the loop through the predictor too, outside Lemma 2's Phi_att);
* ``attack``: c sum_j w_ij phi_ij, the attack residual (Lemma 2's Phi_att);
* ``drift``: -(ref(k+1) - ref(k)), the reference's move (the load's rate, Assumption 1);
* ``deficit``: c (sum_j w_ij - 1) ref(k), non-zero only for the literal (not renormalised)
  softmax;
* ``physical``: pi_i; ``projection``: u_i - v_i (on essential rows below ``SAT_TOL`` under
  RHPC; s_i(k) - x_i(k) under the traditional rule, there 0 unless the output lags);
* ``entering``: P(k+1) (I - P(k)) E(k+1), the errors of GFLs that leave saturation.

P(k+1) drops the rows of nodes that leave the set (so the identity needs no term for them);
||P(k+1) M_ess|| <= ||M_ess|| in the 2-norm and any diagonal-weighted norm. The residual
E_ess(k+1) - P(k+1) M_ess E_ess(k) - Delta(k) equals P(k+1) P(k) (s(k+1) - u), the protocol's
recorded output against eqs. ctrl_gfl / ctrl_gfm recomputed here from the recorded inputs, so an
exact split (< 1e-12) is also an independent check of the update law.

**The bounds** (:func:`analyse`). rho(k) = spectral radius and ||M_ess(k)||_2 (the larger over
the two dimensions); Xi = sup_k ||Delta(k)||; mu_rho = Xi / (1 - sup rho) (the paper's) and
mu_2 = Xi / (1 - sup ||M_ess||_2). Only mu_2 is a bound: the paper's step ||W E|| <= rho ||E||
needs ||W||_2 <= rho(W), false for non-normal W (the attention weights are not symmetric). The
recursion ||E_ess(k+1)|| <= ||M_ess(k)||_2 ||E_ess(k)|| + ||Delta(k)|| gives ||E_ess(k)|| <=
m^k ||E_ess(0)|| + Xi (1 - m^k) / (1 - m), m = sup ||M_ess||_2 < 1; the settling step K* is the
first k with m^k ||E_ess(0)|| <= 1 % of mu_2 (0 from a rest start, E(0) = 0), past which
||E_ess|| <= 1.01 mu_2. ||E|| over all nodes is then within mu_2 plus the largest deviation of the
saturated nodes. The paper's one-step inequality ||E_ess(k+1)|| <= rho ||E_ess(k)|| + Xi and its
matrix step ||M_ess(k) E_ess(k)|| <= rho(M_ess(k)) ||E_ess(k)|| are checked at every step and
their failures counted. Where sup ||M_ess||_2 >= 1, mu_2 is vacuous; :func:`common_lyapunov`
then searches a common quadratic Lyapunov function V = E' P E over the visited matrices
(the recursion's P(k+1) M_ess(k)), an iterative solver rather than an SDP (no cvxpy): a
diagonal P first, then a full P = L L' (L' upper triangular, log-diagonal), each minimising a soft
maximum of ||M_k||_P = ||L' M_k L'^-1||_2 with its analytic gradient (scipy's L-BFGS-B, the
temperature lowered in stages) over a cutting plane of the worst matrices, and certified by
evaluating every visited matrix (a matrix with rho >= 1 rules a CQLF out at once). With
lambda = max ||M_k||_P < 1 the bound is mu_P = Xi_P / (1 - lambda) / sqrt(lambda_min P).

**Lemma 2** (:func:`attack_residual`). Phi_att,i = c |sum_j a_ij phi_ij| per dimension. For a
link j with an injection phi_ij on a fresh packet the score is S_ij = sum_s sigma_s ||r^s_ij -
r^s_i|| >= sigma_1 (||phi_ij|| - d_ij), d_ij = ||x_j(k - tau) - x_i(k)|| the measured honest
distance, so a_ij <= 1 / (1 + H_i e^{sigma_1 (||phi_ij|| - d_ij)^+}), H_i = sum over the honest
links l of the softmax's set of e^{-S_il} (the measured disagreement). The per-step bound is
c sum_j |phi_ij,m| times that; its supremum over all injections (Lemma 2's constant, xi_att) is
c sum_{compromised j} y / sigma_1, y = W(e^{sigma_1 d - 1} / H) (Lambert W), or c d / (1 + H)
when the maximiser would lie below d: finite exactly when an honest neighbour is in the set and
sigma_1 > 0.

The attack enters through the values the receivers used: phi = sanitised received value minus
the delivered true one (the protocol's clipping of |x~| > 1e15 and NaN included, so an external
attacker's non-finite injection is accounted for exactly); ``StepInfo.phi`` is the same up to
rounding.

A :class:`Trajectory` is recorded by :class:`Recorder` (any loop over :func:`rhpc_env.sim.step`,
an RL attacker's included, one episode per member: no mid-episode resets) or
:func:`record_case`, and saved as ``.npz``. Nothing is added to ``StepInfo``: the activation flags
as received are read from the state after the step. Command line::

    python -m rhpc_env.lab.stability --mode islanded --protocol rhpc --attack exponential \
        --physics dynamic --seeds 0 1 2 3 4 --figure out/stability.png
    python -m rhpc_env.lab.stability --trajectory run.npz --figure out/stability.png

:func:`case_summary` returns the table's numbers as a dict (for ``train/reproduce.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rhpc_env import sim
from rhpc_env.atomic import atomic_save, atomic_write_bytes, atomic_write_json
from rhpc_env.config import ScenarioConfig, load_config, packaged_names
from rhpc_env.control.attention import broadcast_sigma, sanitize
from rhpc_env.lab import studies

SAT_TOL = 1e-9
"""|u_i - v_i| of a GFL row under which its projection counts as inactive (it is essential)."""
SPLIT_TOL = 1e-12
"""The split's residual must stay below this."""
BOUND_RTOL = 1e-9
"""Relative slack of the numerical checks of Lemma 2's bound (rounding of the softmax)."""
SETTLE_FRAC = 0.01
"""K*: the first step where the transient m^k ||E_ess(0)|| is at most this fraction of mu_2."""
ULTIMATE_FRAC = 0.25
"""The measured ultimate error is the largest ||E(k)|| over this last fraction of the episode."""

PARTS = ("saturated", "comm", "prediction", "prediction_attacked", "attack", "drift", "deficit",
         "physical", "projection", "entering")

_TRAJ_ARRAYS = ("b", "is_gfm", "lo", "hi", "adj", "sigma1", "x", "s", "ref", "used", "delivered",
                "predicted", "phi", "weights", "scores", "fresh", "held_act", "compromised",
                "attacked", "alive")


# --------------------------------------------------------------------------------------------
# Recording


@dataclass(frozen=True)
class Trajectory:
    """A recorded batch of B runs over T steps: what the split and Lemma 2 need.

    Constants: ``kind`` (protocol), ``c``, ``b`` (N,) pinning gains, ``is_gfm`` (N,), ``lo``,
    ``hi`` (N, 2) the boxes X_i in x-units, ``adj`` (N, N) (i receives from j),
    ``renormalise``, ``attention_enabled``, ``dt_s``. Per step k = 0..T-1 (inputs of step k):
    ``sigma1`` (B, T, N) sigma_1 of each receiver, ``used``, ``delivered``, ``predicted``,
    ``phi``, ``weights`` (B, T, N, N, 2), ``scores``, ``fresh`` (B, T, N, N), ``held_act``
    (B, T, N, N, 2) the activation flags as received. Per step k = 0..T: ``x``, ``s`` (B, T+1,
    N, 2), ``ref`` (B, T+1, 2), ``alive`` (B, T+1). ``compromised`` (B, N, N), ``attacked`` (B,).
    ``meta``: free JSON-able description (mode, physics, attack, seeds).
    """

    kind: str
    c: float
    renormalise: bool
    attention_enabled: bool
    dt_s: float
    b: np.ndarray
    is_gfm: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    adj: np.ndarray
    sigma1: np.ndarray
    x: np.ndarray
    s: np.ndarray
    ref: np.ndarray
    used: np.ndarray
    delivered: np.ndarray
    predicted: np.ndarray
    phi: np.ndarray
    weights: np.ndarray
    scores: np.ndarray
    fresh: np.ndarray
    held_act: np.ndarray
    compromised: np.ndarray
    attacked: np.ndarray
    alive: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def steps(self) -> int:
        return self.x.shape[1] - 1

    @property
    def n(self) -> int:
        return self.x.shape[2]

    def save(self, path: str | Path) -> None:
        """Write the trajectory as a compressed ``.npz`` (atomically)."""
        head = {k: getattr(self, k) for k in ("kind", "c", "renormalise", "attention_enabled",
                                              "dt_s", "meta")}
        arrays = {k: getattr(self, k) for k in _TRAJ_ARRAYS}
        buf = io.BytesIO()
        np.savez_compressed(buf, header=np.array(json.dumps(head, default=str)), **arrays)
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            head = json.loads(str(data["header"]))
            arrays = {k: data[k] for k in _TRAJ_ARRAYS}
        return cls(**head, **arrays)


class Recorder:
    """Records a run of :func:`rhpc_env.sim.step` for the stability analysis.

    ``Recorder(params, state)`` after :func:`sim.reset`, then ``add(state, info, sigma)`` after
    every step (``sigma`` as passed to ``sim.step``, default the config's), then
    :meth:`trajectory`.
    """

    def __init__(self, params: sim.SimParams, state: sim.SimState) -> None:
        self.params = params
        self._steps: dict[str, list[np.ndarray]] = {k: [] for k in (
            "sigma1", "used", "delivered", "predicted", "phi", "weights", "scores", "fresh",
            "held_act")}
        self._states: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "s", "ref", "alive")}
        self._compromised = state.compromised.copy()
        self._attacked = state.attacked.copy()
        self._add_state(state)

    def _add_state(self, state: sim.SimState) -> None:
        for k in self._states:
            self._states[k].append(np.array(getattr(state, k)))

    def add(self, state: sim.SimState, info: sim.StepInfo, sigma: np.ndarray | None = None) -> None:
        """Record one step: ``state`` is the one ``sim.step`` returned with ``info``."""
        p = self.params
        sig = p.sigma if sigma is None else sigma
        b, n = state.x.shape[:2]
        sig1 = broadcast_sigma(sig, b, n)[..., 0] if p.cfg.control.attention.enabled else (
            np.zeros((b, n)))
        rec = self._steps
        rec["sigma1"].append(np.array(sig1, dtype=float))
        for k in ("used", "delivered", "predicted", "phi", "weights", "scores", "fresh"):
            rec[k].append(np.array(getattr(info, k), dtype=bool if k == "fresh" else float))
        rec["held_act"].append(np.array(state.held_act, dtype=float))
        self._add_state(state)

    def trajectory(self, **meta: Any) -> Trajectory:
        """The recorded steps as a :class:`Trajectory` (``meta`` is stored with it)."""
        p = self.params
        st = {k: np.stack(v, axis=1) for k, v in self._states.items()}
        steps = {k: np.stack(v, axis=1) for k, v in self._steps.items()}
        return Trajectory(
            kind=p.protocol.kind, c=p.protocol.c, renormalise=p.protocol.renormalise,
            attention_enabled=bool(p.cfg.control.attention.enabled), dt_s=float(p.cfg.dt_s),
            b=np.array(p.protocol.b), is_gfm=np.array(p.protocol.is_gfm),
            lo=np.array(p.protocol.lo), hi=np.array(p.protocol.hi), adj=np.array(p.graph.adj),
            compromised=self._compromised, attacked=self._attacked, meta=dict(meta),
            **st, **steps,
        )


def record_case(
    cfg: ScenarioConfig, seeds: Sequence[int], predictor: str | None = None,
    sigma: np.ndarray | None = None,
) -> Trajectory:
    """Run ``cfg`` for every seed (one batch, :func:`rhpc_env.lab.studies.run_case`) and record."""
    run = studies.run_case(cfg, seeds, predictor, sigma, recorder=Recorder)
    return case_trajectory(run, seeds)


def case_trajectory(run: studies.CaseRun, seeds: Sequence[int]) -> Trajectory:
    """The trajectory a case run's :class:`Recorder` (``run_case(..., recorder=Recorder)``)
    recorded, with the case's description."""
    cfg = run.cfg
    return run.recording.trajectory(mode=cfg.mode, physics=cfg.physics,
                                    protocol=cfg.control.protocol, attack=cfg.fdi.attack,
                                    load=cfg.load.profile, seeds=list(seeds))


def record_learned_attacker(
    cfg: ScenarioConfig, model_path: str | Path, seeds: Sequence[int]
) -> Trajectory:
    """Run a trained attacker (an SB3 ``.zip`` of ``train/adversary.py``, with the env options it
    was trained with) against the scenario's reference defender for every seed, and record.

    The batch holds the attacked rows and their attack-free twins (the env's damage reference);
    both are analysed, the twins being runs with no attack."""
    from rhpc_env.envs.core import EnvOptions, RHPCCore
    from rhpc_env.lab.evaluation import attacker_policy, model_options

    core = RHPCCore(cfg, len(seeds), learners=("attacker",),
                    options=model_options(EnvOptions(), str(model_path), None))
    policy = attacker_policy(core, str(model_path))
    core.seed(list(seeds))
    core.reset()
    rec = Recorder(core.params, core.state)
    for _ in range(core.T):
        core.step(attacker_action=policy(core.observe("attacker")))
        rec.add(core.state, core.last_info)
    return rec.trajectory(mode=cfg.mode, physics=cfg.physics, protocol=cfg.control.protocol,
                          attack=f"learned ({Path(model_path).parent.name})",
                          load=cfg.load.profile, seeds=list(seeds))


# --------------------------------------------------------------------------------------------
# The split


@dataclass(frozen=True)
class Split:
    """E_ess(k+1) = P(k+1) M_ess(k) E_ess(k) + Delta(k) over a trajectory (see the module doc).

    ``ess`` (B, T+1, N, 2) P(k) (P(T) = P(T-1)); ``m_ess`` (B, T, 2, N, N) M_ess(k) per
    dimension (zero outside ess(k)); ``m_next`` the same with the rows leaving at k+1 zeroed;
    ``e``, ``e_ess`` (B, T+1, N, 2); ``parts`` name -> (B, T, N, 2); ``delta`` their sum;
    ``residual`` (B, T, N, 2) of the identity; ``law_residual`` (B, T, N, 2) s(k+1) minus eqs.
    ctrl_gfl / ctrl_gfm on every row; ``valid`` (B, T) the step's network solve succeeded.
    """

    ess: np.ndarray
    m_ess: np.ndarray
    m_next: np.ndarray
    e: np.ndarray
    e_ess: np.ndarray
    parts: dict[str, np.ndarray]
    delta: np.ndarray
    residual: np.ndarray
    law_residual: np.ndarray
    valid: np.ndarray


def _candidates(traj: Trajectory) -> np.ndarray:
    """(B, T, N, N, 2) bool: the neighbours a row's consensus may use (the kernel's ``cand``):
    every link for GFLs and the traditional rule, the active ones for RHPC-family GFMs."""
    adj = traj.adj[None, None, :, :, None]
    if traj.kind in ("wmsr", "median"):
        return traj.weights > 0
    if traj.kind == "traditional":
        return np.broadcast_to(adj, traj.weights.shape)
    gfm = traj.is_gfm[None, None, :, None, None]
    return adj & (~gfm | (traj.held_act > 0.5))


def _softmax_set(traj: Trajectory) -> np.ndarray:
    """(B, T, N, N, 2) bool: the links the softmax's denominator runs over (every link, except
    the active ones for a renormalised RHPC GFM)."""
    if traj.kind == "rhpc" and not traj.renormalise:
        return np.broadcast_to(traj.adj[None, None, :, :, None], traj.weights.shape)
    return _candidates(traj)


def _used(traj: Trajectory) -> np.ndarray:
    """The values the protocol consumed: ``used`` sanitised as its kernel does (0 off links)."""
    return np.where(traj.adj[None, None, :, :, None], sanitize(traj.used), 0.0)


def injected(traj: Trajectory) -> np.ndarray:
    """(B, T, N, N, 2) the injection that entered: sanitised received minus delivered value on
    fresh packets, 0 elsewhere (lost packets carry no new injection)."""
    fresh = traj.fresh[..., None] & traj.adj[None, None, :, :, None]
    return np.where(fresh, _used(traj) - traj.delivered, 0.0)


def _wsum(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """sum_j w_ij v_ij over the sender axis: (B, T, N, N, 2) -> (B, T, N, 2)."""
    return np.einsum("btijm,btijm->btim", w, v)


def split(traj: Trajectory, sat_tol: float = SAT_TOL) -> Split:
    """Rebuild M_ess(k) and the named parts of Delta(k) at every step (module doc)."""
    c, n = traj.c, traj.n
    x, s, ref = traj.x, traj.s, traj.ref
    xk, xn, sk, sn = x[:, :-1], x[:, 1:], s[:, :-1], s[:, 1:]
    rk, rn = ref[:, :-1, None, :], ref[:, 1:, None, :]
    w = traj.weights
    has_any = _candidates(traj).any(axis=3)  # (B, T, N, 2)
    eye = np.eye(n, dtype=bool)[None, None, :, :, None]
    wt = w + (eye & ~has_any[:, :, :, None, :])  # self weight where no candidate: consensus = x_i
    cons = _wsum(w, _used(traj)) + np.where(has_any, 0.0, xk)
    gfm = traj.is_gfm[None, None, :, None]
    gain = traj.b[None, None, :, None]
    v = (1.0 - c) * xk + c * cons + np.where(gfm, c * (gain * (rk - xk)), 0.0)
    if traj.kind == "traditional":
        law_gfl = sk + c * (cons - xk)
    else:
        law_gfl = np.clip(v, traj.lo, traj.hi)
    law = np.where(gfm, v, law_gfl)
    proj, phys = law - v, xn - sn
    if traj.kind == "traditional":  # no projection: unsaturated = the command stays in its box
        inside = (sk >= traj.lo) & (sk <= traj.hi) & (sn >= traj.lo) & (sn <= traj.hi)
    else:  # the paper's: the projection is inactive
        inside = np.abs(proj) <= sat_tol
    ess_k = gfm | inside
    ess = np.concatenate([ess_k, ess_k[:, -1:]], axis=1)
    e = x - ref[:, :, None, :]
    e_ess = np.where(ess, e, 0.0)

    adj5 = traj.adj[None, None, :, :, None]
    fresh = traj.fresh[..., None]
    honest = np.where(fresh, traj.delivered, _used(traj))  # lost: the predictor's estimate
    dev = np.where(adj5, honest - xk[:, :, None, :, :], 0.0)  # x^~ - phi - x_j(k)
    hit = (traj.compromised & traj.attacked[:, None, None])[:, None, :, :, None]
    lost = np.where(fresh, 0.0, dev)
    sat_e = np.where(ess_k, 0.0, e[:, :-1])[:, :, None, :, :]  # e_j(k) of saturated j
    rows = {
        "saturated": c * _wsum(wt, np.broadcast_to(sat_e, wt.shape)),
        "comm": c * _wsum(w, np.where(fresh, dev, 0.0)),
        "prediction": c * _wsum(w, np.where(hit, 0.0, lost)),
        "prediction_attacked": c * _wsum(w, np.where(hit, lost, 0.0)),
        "attack": c * _wsum(w, injected(traj)),
        "drift": np.broadcast_to(-(rn - rk), xk.shape),
        "deficit": c * (wt.sum(axis=3) - 1.0) * rk,
        "physical": phys,
        "projection": proj,
    }
    keep = ess_k & ess[:, 1:]
    parts = {k: np.where(keep, val, 0.0) for k, val in rows.items()}
    parts["entering"] = np.where(ess[:, 1:] & ~ess_k, e[:, 1:], 0.0)

    diag = eye[..., 0] * (1.0 - c - c * traj.b)[None, None, :, None]  # (1, 1, N, N)
    m_full = c * np.moveaxis(wt, -1, 2) + diag[:, :, None]  # (B, T, 2, N, N)
    pk = np.moveaxis(ess_k, -1, 2)  # (B, T, 2, N)
    m_ess = m_full * pk[..., :, None] * pk[..., None, :]
    m_next = m_ess * np.moveaxis(ess[:, 1:], -1, 2)[..., :, None]
    delta = sum(parts.values())
    lin = np.einsum("btmij,btjm->btim", m_next, e_ess[:, :-1])
    residual = e_ess[:, 1:] - lin - delta
    return Split(ess=ess, m_ess=m_ess, m_next=m_next, e=e, e_ess=e_ess, parts=parts,
                 delta=delta, residual=residual, law_residual=sn - law,
                 valid=traj.alive[:, 1:].copy())


def spectra(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spectral radius and 2-norm of stacked per-dimension matrices (..., 2, N, N), the larger
    over the two dimensions (the block-diagonal matrix's): two arrays of shape (...)."""
    rho = np.abs(np.linalg.eigvals(m)).max(axis=(-1, -2))
    norm2 = np.linalg.norm(m, ord=2, axis=(-2, -1)).max(axis=-1)
    return rho, norm2


# --------------------------------------------------------------------------------------------
# Lemma 2


def _logsumexp(a: np.ndarray, axis: int) -> np.ndarray:
    """log sum exp over ``axis`` (-inf where every entry is -inf)."""
    top = np.max(a, axis=axis, keepdims=True)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - safe), axis=axis, keepdims=True)) + safe
    return np.squeeze(out, axis=axis)


def _expit(z: np.ndarray) -> np.ndarray:
    """1 / (1 + e^{-z}) without overflow."""
    ez = np.exp(-np.abs(z))
    return np.where(z >= 0, 1.0 / (1.0 + ez), ez / (1.0 + ez))


def wright_omega(z: np.ndarray) -> np.ndarray:
    """y > 0 with y + log y = z (y = W(e^z), Lambert W), by Newton's method in log y (the
    function e^u + u - z is convex and increasing and the start lies right of the root, so the
    iterates decrease monotonically to it)."""
    z = np.asarray(z, dtype=float)
    u = np.where(z > 1.0, np.log(np.maximum(z, 1.0)), z)
    for _ in range(60):
        eu = np.exp(np.minimum(u, 700.0))
        u = u - (eu + u - z) / (eu + 1.0)
    return np.exp(u)


@dataclass(frozen=True)
class AttackResidual:
    """Lemma 2 on a trajectory: ``phi_att`` (B, T, N, 2) c |sum_j a_ij phi_ij|, ``bound`` the
    per-step analytic bound with the measured honest distance and disagreement, ``xi_att``
    (B, T, N) its supremum over every injection on the compromised links (inf where no honest
    neighbour is in the softmax's set or sigma_1 = 0), all NaN for protocols without attention."""

    phi_att: np.ndarray
    bound: np.ndarray
    xi_att: np.ndarray


def attack_residual(traj: Trajectory) -> AttackResidual:
    """Phi_att and Lemma 2's bound at every step (module doc)."""
    c, phi = traj.c, injected(traj)
    phi_att = c * np.abs(_wsum(traj.weights, phi))
    if traj.kind not in ("rhpc", "traditional"):
        nan = np.full(phi_att.shape, np.nan)
        return AttackResidual(phi_att, nan, nan[..., 0])
    xi = sanitize(traj.x[:, :-1, :, None, :])
    d = np.linalg.norm(traj.delivered - xi, axis=-1)  # (B, T, N, N) honest distance
    phin = np.linalg.norm(phi, axis=-1)
    hit = phin > 0
    sig1 = traj.sigma1[..., None]  # (B, T, N, 1)
    pool = _softmax_set(traj)
    scores = traj.scores[..., None]
    log_h = _logsumexp(np.where(pool & ~hit[..., None], scores, -np.inf), axis=3)
    lower = sig1 * np.maximum(phin - d, 0.0)  # S_ij >= sigma_1 (||phi|| - d)^+
    frac = _expit(-(lower[..., None] + log_h[:, :, :, None, :]))  # a_ij <= 1/(1 + H e^L)
    bound = c * np.sum(np.where(hit[..., None], np.abs(phi) * frac, 0.0), axis=3)

    comp = (traj.compromised & traj.attacked[:, None, None])[:, None] & traj.fresh
    log_hc = _logsumexp(np.where(pool & ~comp[..., None], scores, -np.inf), axis=3).min(axis=-1)
    log_hc = log_hc[..., None]  # (B, T, N, 1), the smaller over the dimensions
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        y = wright_omega(sig1 * d - 1.0 - log_hc)
        peak = np.where(y + 1.0 >= sig1 * d, y / sig1, d / (1.0 + np.exp(log_hc)))
    finite = (sig1 > 0) & np.isfinite(log_hc)
    peak = np.where(finite, peak, np.inf)
    xi_att = c * np.sum(np.where(comp, peak, 0.0), axis=3)
    return AttackResidual(phi_att, bound, xi_att)


# --------------------------------------------------------------------------------------------
# Lyapunov search


@dataclass(frozen=True)
class Lyapunov:
    """Result of :func:`common_lyapunov`: ``found`` (max_k ||M_k||_P < 1 on every visited
    matrix), ``structure`` ('identity', 'diagonal' or 'full'), ``lam`` that maximum, ``p`` the
    matrix (N, N), ``cond`` its condition number, ``method`` in words."""

    found: bool
    structure: str
    lam: float
    p: np.ndarray
    cond: float
    method: str

    def as_dict(self) -> dict[str, Any]:
        return {"found": self.found, "structure": self.structure, "lam": self.lam,
                "cond": self.cond, "method": self.method}


def _p_norms(mats: np.ndarray, lt: np.ndarray) -> np.ndarray:
    """||M||_P = ||L' M L'^-1||_2 for P = L L' (lt = L'), over stacked M (K, N, N)."""
    return np.linalg.norm(lt @ mats @ np.linalg.inv(lt), ord=2, axis=(-2, -1))


def _factor(theta: np.ndarray, n: int, structure: str) -> np.ndarray:
    """L' (upper triangular) from log-parameters; the first diagonal entry is fixed at 1."""
    if structure == "diagonal":
        return np.diag(np.exp(np.concatenate([[0.0], theta])))
    lt = np.zeros((n, n))
    lt[np.diag_indices(n)] = np.exp(np.concatenate([[0.0], theta[:n - 1]]))
    lt[np.triu_indices(n, 1)] = theta[n - 1:]
    return lt


def _soft_max_norm(theta: np.ndarray, mats: np.ndarray, structure: str,
                   temp: float) -> tuple[float, np.ndarray]:
    """temp log sum_k exp(||M_k||_P / temp) and its gradient in theta (P from
    :func:`_factor`): with A = L' M L'^-1 and top singular vectors u, v, d||A|| / dL' =
    (L'^-1 (A v u' - v u' A))'."""
    n = mats.shape[-1]
    lt = _factor(theta, n, structure)
    inv = np.linalg.inv(lt)
    a = lt @ mats @ inv
    u, sv, vh = np.linalg.svd(a)
    top = sv[:, 0]
    peak = top.max()
    w = np.exp((top - peak) / temp)
    value = peak + temp * math.log(w.sum())
    w /= w.sum()
    vu = vh[:, 0, :, None] * u[:, None, :, 0]  # v u'
    grad_lt = np.einsum("k,kij->ji", w, inv @ (a @ vu - vu @ a))
    d = np.diag(grad_lt)[1:] * np.exp(theta[:n - 1])
    if structure == "diagonal":
        return value, d
    return value, np.concatenate([d, grad_lt[np.triu_indices(n, 1)]])


def common_lyapunov(mats: np.ndarray, rounds: int = 6, subset: int = 128) -> Lyapunov:
    """Search P > 0 with ||M_k||_P < 1 for every visited M_k (K, N, N) (module doc): identity,
    then diagonal, then full P (started from the best diagonal; skipped when the diagonal's
    lambda is within half the gap 1 - rho of the largest spectral radius rho, a lower bound),
    each minimising a soft maximum of ||M_k||_P (L-BFGS-B with its analytic gradient, the
    temperature lowered in stages) over a cutting-plane subset of the matrices (the worst ones
    so far), certified on all."""
    from scipy.optimize import minimize

    mats = np.asarray(mats, dtype=float)
    n = mats.shape[-1]
    if len(mats):  # near-repeats add nothing to the certificate's difficulty: drop them
        mats = np.unique(np.round(mats, 6), axis=0)
    lam = float(_p_norms(mats, np.eye(n)).max()) if len(mats) else 0.0
    best = Lyapunov(lam < 1.0, "identity", lam, np.eye(n), 1.0, "P = I (the 2-norm)")
    if best.found or not len(mats):
        return best
    rho = float(np.abs(np.linalg.eigvals(mats)).max())
    if rho >= 1.0:  # ||M||_P >= rho(M) for every P: no CQLF can exist
        return Lyapunov(False, "none", rho, np.eye(n), math.inf,
                        f"impossible: a visited matrix has spectral radius {rho:.4g} >= 1")
    theta = np.zeros(n - 1)
    for structure in ("diagonal", "full"):
        if structure == "full":
            theta = np.concatenate([theta, np.zeros(n * (n - 1) // 2)])
        bounds = [(-12.0, 12.0)] * (n - 1) + [(-1e3, 1e3)] * (len(theta) - n + 1)
        every = _p_norms(mats, _factor(theta, n, structure))
        idx = np.argsort(every)[-subset:]
        for temp in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
            for _ in range(rounds):
                res = minimize(_soft_max_norm, theta, args=(mats[idx], structure, temp),
                               jac=True, method="L-BFGS-B", bounds=bounds,
                               options={"maxiter": 300})
                theta = res.x
                every = _p_norms(mats, _factor(theta, n, structure))
                if every.max() <= every[idx].max() + 1e-12:
                    break
                idx = np.union1d(idx, np.argsort(every)[-subset:])
        lt = _factor(theta, n, structure)
        p = lt.T @ lt
        ev = np.linalg.eigvalsh(p)
        cand = Lyapunov(bool(every.max() < 1.0), structure, float(every.max()), p,
                        float(ev[-1] / ev[0]),
                        f"{structure} P, L-BFGS-B on a soft maximum of ||M_k||_P, cutting "
                        f"plane over {len(mats)} distinct visited matrices")
        if cand.lam < best.lam:
            best = cand
        if best.found and best.lam - rho <= 0.5 * (1.0 - rho):  # else a full P may do better
            break
    return best


# --------------------------------------------------------------------------------------------
# The analysis


@dataclass(frozen=True)
class Analysis:
    """Per-seed (B,) results of :func:`analyse` and the per-step series behind them."""

    traj: Trajectory
    split: Split
    attack: AttackResidual
    rho: np.ndarray  # (B, T)
    norm2: np.ndarray  # (B, T)
    delta_norm: np.ndarray  # (B, T)
    e_ess_norm: np.ndarray  # (B, T + 1)
    e_all_norm: np.ndarray  # (B, T + 1)
    e_sat_norm: np.ndarray  # (B, T + 1)
    seeds: dict[str, np.ndarray]  # name -> (B,)
    lyapunov: Lyapunov | None
    lyapunov_mu: np.ndarray | None  # (B,) the CQLF's bound in the 2-norm, where found


def _masked_max(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Max over the trailing axis where ``mask``, per leading row (-inf where none)."""
    return np.where(mask, a, -np.inf).max(axis=-1)


def _frob(a: np.ndarray) -> np.ndarray:
    """||.|| over the trailing (N, 2) axes."""
    return np.sqrt(np.sum(a * a, axis=(-2, -1)))


def _uub(y: np.ndarray, m: np.ndarray, xi: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, ...]:
    """Theorem 1 in the 2-norm per seed: (K*, the recursion's bound m^k y0 + Xi (1 - m^k) /
    (1 - m) holds at every k, ||E_ess|| <= 1.01 mu_2 past K*), each (B,), from ||E_ess(k)||
    ``y`` (B, T + 1), m = sup ||M_ess||_2 and Xi (B,), ``ok`` (B, T + 1) the states to check.
    Where m >= 1 the bound is vacuous: K* = -1 and both flags False."""
    contract = m < 1.0
    mc = np.where(contract, m, 0.5)[:, None]
    mu = (xi / (1.0 - mc[:, 0]))[:, None]
    k = np.arange(y.shape[1])[None]
    y0 = y[:, :1]
    seq = mc ** k * y0 + xi[:, None] * (1.0 - mc ** k) / (1.0 - mc)
    holds = np.all((y <= seq * (1 + 1e-12) + SPLIT_TOL) | ~ok, axis=1) & contract
    with np.errstate(divide="ignore", invalid="ignore"):
        need = np.log(SETTLE_FRAC * mu / y0) / np.log(mc)
    settle = np.where(y0 <= SETTLE_FRAC * mu, 0, np.ceil(np.nan_to_num(need, posinf=0.0)))
    settle = np.where(contract, settle[:, 0], -1).astype(int)
    past = (k >= settle[:, None]) & ok
    within = np.all((y <= (1 + SETTLE_FRAC) * mu + SPLIT_TOL) | ~past, axis=1) & contract
    return settle, holds, within


def _seed_max(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(B,) the largest entry of ``a`` (B, T, ...) over the steps where ``mask`` (B, T)."""
    a = a.reshape(a.shape[0], a.shape[1], -1).max(axis=-1)
    return _masked_max(a, mask)


def _seed_stats(traj: Trajectory, sp: Split, att: AttackResidual, rho: np.ndarray,
                norm2: np.ndarray) -> dict[str, np.ndarray]:
    """The per-seed (B,) numbers of :class:`Analysis` (see :func:`summarise` for their names)."""
    valid = sp.valid
    ok = np.concatenate([np.ones((traj.batch, 1), bool), valid], axis=1)
    ult = ok & (np.arange(traj.steps + 1) >= math.ceil((1.0 - ULTIMATE_FRAC) * traj.steps))
    dn, y, y_all = _frob(sp.delta), _frob(sp.e_ess), _frob(sp.e)
    y_sat = _frob(sp.e - sp.e_ess)
    y_dim = np.sqrt(np.sum(sp.e * sp.e, axis=-2))  # (B, T + 1, 2): ||E|| in P and in Q
    m, r, xi = _masked_max(norm2, valid), _masked_max(rho, valid), _masked_max(dn, valid)
    with np.errstate(divide="ignore"):
        mu_rho = np.where(r < 1.0, xi / (1.0 - r), np.inf)
        mu_2 = np.where(m < 1.0, xi / (1.0 - m), np.inf)
    settle, holds, within = _uub(y, m, xi, ok)
    yk, yn = y[:, :-1], y[:, 1:]
    mv = _frob(np.einsum("btmij,btjm->btim", sp.m_ess, sp.e_ess[:, :-1]))
    sat = _masked_max(y_sat, ok)
    pa, bd = att.phi_att, att.bound
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(bd > 0, pa / bd, 0.0)
    out = {
        "split_residual": _masked_max(_frob(sp.residual), valid),
        "law_residual": _seed_max(np.abs(sp.law_residual), valid),
        "sup_rho": r, "sup_norm2": m, "xi": xi, "mu_rho": mu_rho, "mu_2": mu_2,
        "settling_step": settle, "uub_holds": holds, "uub_past_settling": within,
        "ultimate_error": _masked_max(y_all, ult), "ultimate_error_ess": _masked_max(y, ult),
        "ultimate_error_p": _masked_max(y_dim[..., 0], ult),
        "ultimate_error_q": _masked_max(y_dim[..., 1], ult),
        "max_error": _masked_max(y_all, ok), "max_error_ess": _masked_max(y, ok),
        "max_sat_deviation": sat,
        "all_within_bound": np.all((y_all <= (mu_2 + sat)[:, None] + SPLIT_TOL) | ~ok, axis=1),
        "exceeds_mu_rho": np.sum((y > mu_rho[:, None]) & ok, axis=1),
        "one_step_fail": np.sum((yn > r[:, None] * yk + xi[:, None] + SPLIT_TOL) & valid, 1),
        "one_step_matrix_fail": np.sum((mv > rho * yk * (1 + 1e-12) + SPLIT_TOL) & valid, 1),
        "one_step_2norm_fail": np.sum((yn > norm2 * yk + dn + SPLIT_TOL) & valid, axis=1),
        "steps": valid.sum(axis=1),
        "phi_att_max": np.maximum(_seed_max(pa, valid), 0.0),
        "phi_att_bound_ratio": (np.maximum(_seed_max(ratio, valid), 0.0)
                                if np.isfinite(bd).any() else np.full(traj.batch, np.nan)),
        "lemma2_violations": np.sum((pa > bd * (1 + BOUND_RTOL) + 1e-300)
                                    & valid[..., None, None], axis=(1, 2, 3)),
        "xi_att": np.maximum(_seed_max(att.xi_att, valid), 0.0),
        "ref_drift_max": _seed_max(np.abs(np.diff(traj.ref, axis=1)), valid),
    }
    out.update({f"part_{k}": _masked_max(_frob(v), valid) for k, v in sp.parts.items()})
    return out


def analyse(traj: Trajectory, lyapunov: bool | None = None) -> Analysis:
    """Split, spectra, Lemma 2 and the UUB bounds of every seed; ``lyapunov`` None searches a
    CQLF only where sup ||M_ess||_2 >= 1, True always, False never."""
    sp = split(traj)
    att = attack_residual(traj)
    rho, norm2 = spectra(sp.m_ess)
    seeds = _seed_stats(traj, sp, att, rho, norm2)
    cq, cq_mu = None, None
    if lyapunov or (lyapunov is None and not np.all(seeds["sup_norm2"] < 1.0)):
        cq = common_lyapunov(sp.m_next[sp.valid].reshape(-1, traj.n, traj.n))
        if cq.found:
            cq_mu, seeds["lyapunov_holds"] = _lyapunov_bound(cq, sp)
    return Analysis(traj=traj, split=sp, attack=att, rho=rho, norm2=norm2,
                    delta_norm=_frob(sp.delta), e_ess_norm=_frob(sp.e_ess), e_all_norm=_frob(sp.e),
                    e_sat_norm=_frob(sp.e - sp.e_ess), seeds=seeds, lyapunov=cq,
                    lyapunov_mu=cq_mu)


def _lyapunov_bound(cq: Lyapunov, sp: Split) -> tuple[np.ndarray, np.ndarray]:
    """(B,) the CQLF's ultimate bound in the 2-norm, mu_P = Xi_P / (1 - lambda) /
    sqrt(lambda_min P), and whether ||E_ess(k)|| <= lambda^k ||E_ess(0)||_P / sqrt(lambda_min P)
    + mu_P held at every step."""
    lt = np.linalg.cholesky(cq.p).T
    to_p = 1.0 / math.sqrt(np.linalg.eigvalsh(cq.p)[0])

    def p_norm(a: np.ndarray) -> np.ndarray:
        return _frob(np.einsum("ij,btjm->btim", lt, a))

    ok = np.concatenate([np.ones((sp.valid.shape[0], 1), bool), sp.valid], axis=1)
    mu = _masked_max(p_norm(sp.delta), sp.valid) / (1.0 - cq.lam) * to_p
    k = np.arange(ok.shape[1])[None]
    bound = cq.lam ** k * p_norm(sp.e_ess)[:, :1] * to_p + mu[:, None]
    holds = np.all((_frob(sp.e_ess) <= bound * (1 + 1e-12) + SPLIT_TOL) | ~ok, axis=1)
    return mu, holds


# --------------------------------------------------------------------------------------------
# Summaries, table, figure, command line


def summarise(an: Analysis) -> dict[str, Any]:
    """The table's numbers over the batch (JSON-able; inf where a bound is vacuous).

    The constants are pooled over the seeds (sup rho, sup ||M_ess||_2, Xi: the largest; mu from
    them, so it bounds every seed); errors are the largest over seeds; step counts are summed,
    fractions are per valid step.
    """
    s = an.seeds
    steps = int(s["steps"].sum())
    r, m, xi = float(s["sup_rho"].max()), float(s["sup_norm2"].max()), float(s["xi"].max())
    lemma_ok = bool(s["lemma2_violations"].sum() == 0)
    cq = an.lyapunov
    out: dict[str, Any] = {
        **{k: an.traj.meta.get(k) for k in ("mode", "protocol", "physics", "attack", "load",
                                            "seeds")},
        "split_residual": float(s["split_residual"].max()),
        "law_residual": float(s["law_residual"].max()),
        "sup_rho": r, "sup_norm2": m, "xi": xi,
        "mu_rho": xi / (1.0 - r) if r < 1.0 else math.inf,
        "mu_2": xi / (1.0 - m) if m < 1.0 else math.inf,
        "settling_step": int(s["settling_step"].max()),
        "ultimate_error": float(s["ultimate_error"].max()),
        "ultimate_error_ess": float(s["ultimate_error_ess"].max()),
        "ultimate_error_p": float(s["ultimate_error_p"].max()),
        "ultimate_error_q": float(s["ultimate_error_q"].max()),
        "max_error": float(s["max_error"].max()),
        "max_error_ess": float(s["max_error_ess"].max()),
        "max_sat_deviation": float(s["max_sat_deviation"].max()),
        "uub_holds": bool(s["uub_holds"].all()),
        "all_within_bound": bool(s["all_within_bound"].all()),
        "exceeds_mu_rho": int(s["exceeds_mu_rho"].sum()),
        "steps": steps,
        "one_step_fail": int(s["one_step_fail"].sum()),
        "one_step_fail_fraction": float(s["one_step_fail"].sum() / max(steps, 1)),
        "one_step_matrix_fail": int(s["one_step_matrix_fail"].sum()),
        "one_step_matrix_fail_fraction": float(s["one_step_matrix_fail"].sum() / max(steps, 1)),
        "one_step_2norm_fail": int(s["one_step_2norm_fail"].sum()),
        "phi_att_max": float(s["phi_att_max"].max()),
        "phi_att_bound_ratio": float(np.max(s["phi_att_bound_ratio"])),
        "lemma2_violations": int(s["lemma2_violations"].sum()),
        "lemma2_holds": lemma_ok,
        "xi_att": float(s["xi_att"].max()),
        "ref_drift_max": float(s["ref_drift_max"].max()),
        "parts": {k: float(s[f"part_{k}"].max()) for k in PARTS},
        "lyapunov": None if cq is None else cq.as_dict(),
        "mu_lyapunov": None if an.lyapunov_mu is None else float(an.lyapunov_mu.max()),
        "lyapunov_holds": (None if "lyapunov_holds" not in s
                           else bool(np.all(s["lyapunov_holds"]))),
    }
    return out


def case_summary(
    cfg: ScenarioConfig, seeds: Sequence[int], predictor: str | None = None,
    sigma: np.ndarray | None = None, lyapunov: bool | None = None,
) -> dict[str, Any]:
    """Record ``cfg`` for ``seeds`` (one batch) and return :func:`summarise` of its analysis."""
    return summarise(analyse(record_case(cfg, seeds, predictor, sigma), lyapunov=lyapunov))


def verdict(summary: dict[str, Any]) -> list[str]:
    """Plain sentences: which of the theorem's assumptions and conclusions held on the run."""
    s, lines = summary, []
    lines.append(f"split exact: residual {s['split_residual']:.2e} "
                 f"({'<' if s['split_residual'] < SPLIT_TOL else '>='} {SPLIT_TOL:g}); law "
                 f"(eqs. ctrl_gfl / ctrl_gfm) reproduced to {s['law_residual']:.2e}")
    if s["sup_norm2"] < 1.0:
        lines.append(f"sup ||M_ess||_2 = {s['sup_norm2']:.4f} < 1: mu_2 = {s['mu_2']:.4g} is a "
                     f"valid bound; ||E_ess|| within it: {s['uub_holds']}")
    else:
        lines.append(f"sup ||M_ess||_2 = {s['sup_norm2']:.4f} >= 1: the 2-norm bound is "
                     "VACUOUS (the theorem's contraction assumption fails in the 2-norm)")
        cq = s["lyapunov"] or {}
        if cq.get("found"):
            lines.append(f"  a common quadratic Lyapunov function exists ({cq['structure']} P, "
                         f"lambda = {cq['lam']:.4f}, cond {cq['cond']:.3g}): valid bound "
                         f"mu_P = {s['mu_lyapunov']:.4g}; ||E_ess|| within it: "
                         f"{s['lyapunov_holds']}")
        else:
            lines.append(f"  no common quadratic Lyapunov function found: {cq.get('method')}")
    if s["sup_rho"] >= 1.0:
        lines.append(f"sup rho = {s['sup_rho']:.4f} >= 1: the paper's rho < 1 assumption FAILS")
    lines.append(f"the paper's one-step inequality ||E(k+1)|| <= rho ||E(k)|| + Xi failed at "
                 f"{s['one_step_fail']} of {s['steps']} steps; its step ||M E|| <= rho(M) ||E|| "
                 f"at {s['one_step_matrix_fail']} ({100 * s['one_step_matrix_fail_fraction']:.1f}"
                 "%): ||M||_2 <= rho(M) does not hold for the non-normal M_ess")
    lines.append(f"Lemma 2: max Phi_att = {s['phi_att_max']:.3g}, max Phi_att / bound = "
                 f"{s['phi_att_bound_ratio']:.4f}, violations {s['lemma2_violations']}; "
                 f"xi_att (sup over injections) = {s['xi_att']:.3g}")
    return lines


_COLUMNS = (("sup rho", "sup_rho", ".4f"), ("sup ||M||2", "sup_norm2", ".4f"), ("Xi", "xi", ".3g"),
            ("mu_rho", "mu_rho", ".3g"), ("mu_2", "mu_2", ".3g"),
            ("ult. ||E||", "ultimate_error", ".3g"), ("max ||E_ess||", "max_error_ess", ".3g"),
            ("1-step fails", "one_step_fail", "d"),
            ("||ME||>rho||E||", "one_step_matrix_fail_fraction", ".1%"),
            ("max Phi/bound", "phi_att_bound_ratio", ".3f"), ("xi_att", "xi_att", ".3g"))


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """A markdown table of summaries (one row each)."""
    head = ["case"] + [c[0] for c in _COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = " ".join(str(r.get(k)) for k in ("mode", "protocol", "physics", "attack"))
        cells = [format(r[key], fmt) for _, key, fmt in _COLUMNS]
        lines.append("| " + " | ".join([name] + cells) + " |")
    return "\n".join(lines)


def plot(an: Analysis, path: str | Path) -> None:
    """Write a PNG: ||E_ess(k)||, ||E(k)|| against mu (top), Phi_att against Lemma 2 (bottom)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    summ = summarise(an)
    t = np.arange(an.traj.steps + 1) * an.traj.dt_s
    fig = Figure(figsize=(8.0, 6.5))
    FigureCanvasAgg(fig)
    top, bot = fig.subplots(2, 1, sharex=True)
    floor = 1e-6
    ok = np.concatenate([np.ones((an.traj.batch, 1), bool), an.split.valid], axis=1)

    def env(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The largest over the seeds (and over trailing axes) per step."""
        a = a.reshape(a.shape[0], a.shape[1], -1).max(axis=-1)
        return np.maximum(np.where(mask, np.nan_to_num(a), 0.0).max(axis=0), floor)

    top.semilogy(t, env(an.e_ess_norm[..., None], ok), "C0", lw=1.0, label="||E_ess(k)||")
    top.semilogy(t, env(an.e_all_norm[..., None], ok), "C1--", lw=0.8,
                 label="||E(k)|| (all nodes)")
    v = an.split.valid
    bot.semilogy(t[1:], env(an.attack.phi_att, v), "C3", lw=0.8, label="max_i Phi_att,i")
    bot.semilogy(t[1:], env(an.attack.bound, v), "k--", lw=0.8,
                 label="Lemma 2 bound (per step)")
    xa = np.maximum.accumulate(np.clip(env(an.attack.xi_att, v), floor, 1e6))
    bot.semilogy(t[1:], xa, "C2:", lw=1.0, label="xi_att (sup over injections, so far)")
    for key, style, name in (("mu_2", "C0-", "mu_2 = Xi/(1-sup||M||2)"),
                             ("mu_rho", "C0:", "mu_rho = Xi/(1-sup rho) (paper)"),
                             ("mu_lyapunov", "C4-.", "mu_P (CQLF)")):
        val = summ.get(key)
        if val is not None and math.isfinite(val):
            top.axhline(val, color=style[:2], ls=style[2:], lw=1.2, label=f"{name} = {val:.3g}")
    if not math.isfinite(summ["mu_2"]):
        top.text(0.15, 0.04, f"mu_2 vacuous: sup ||M_ess||_2 = {summ['sup_norm2']:.4f} >= 1",
                 transform=top.transAxes, fontsize=8, va="bottom", color="C3")
    top.set_ylabel("synchronisation error")
    top.set_title(" ".join(str(summ.get(k)) for k in ("mode", "protocol", "physics", "attack"))
                  + f" (largest over {an.traj.batch} seeds)")
    top.legend(fontsize=7, loc="lower right")
    bot.set_ylabel("attack residual")
    bot.set_xlabel("t (s)")
    bot.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    atomic_save(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=100), suffix=".png")


def with_ou_load(cfg: ScenarioConfig, rate_mw: float, sigma_mw: float = 0.5) -> ScenarioConfig:
    """``cfg`` with an Ornstein-Uhlenbeck load whose step is clipped at ``rate_mw`` (P; Q at half
    of it, MVAr): Assumption 1's bound, binding since sigma sqrt(dt) exceeds it."""
    ou = dataclasses.replace(cfg.load.ou, sigma_p_mw=sigma_mw, sigma_q_mvar=sigma_mw / 2,
                             max_step_p_mw=rate_mw, max_step_q_mvar=rate_mw / 2)
    return cfg.replace(load=dataclasses.replace(cfg.load, profile="ou", ou=ou))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rhpc_env.lab.stability", description=(
        "Check Lemma 2 and Theorem 1 (UUB) on a fresh case study or a saved trajectory."))
    p.add_argument("--trajectory", type=Path, help="analyse this .npz instead of a fresh run")
    p.add_argument("--attacker-model", type=Path,
                   help="run this trained attacker (.zip of train/adversary.py) against the "
                        "RHPC defender of --mode instead of a scripted attack")
    p.add_argument("--mode", default="islanded", choices=["grid_connected", "islanded"])
    p.add_argument("--protocol", default="rhpc",
                   choices=["rhpc", "traditional", "wmsr", "median"])
    p.add_argument("--attack", default="exponential",
                   help=f"'none' or one of {packaged_names('attacks')}")
    p.add_argument("--physics", default="dynamic", choices=["quasi_static", "dynamic"],
                   help="passed explicitly (default dynamic, DESIGN.md 2b)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--predictor", choices=["hold", "lstm"], default=None)
    p.add_argument("--ou-rate", type=float, default=None,
                   help="replace the ramp by an OU load with this rate bound (MW per step)")
    p.add_argument("--lyapunov", choices=["auto", "always", "never"], default="auto")
    p.add_argument("--save-trajectory", type=Path, help="write the recorded run (.npz)")
    p.add_argument("--figure", type=Path, help="write the figure (.png)")
    p.add_argument("--json", type=Path, help="write the summary (.json)")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command line entry: run or load, analyse, print the table and verdict, write files."""
    args = _parser().parse_args(argv)
    if args.trajectory is not None:
        traj = Trajectory.load(args.trajectory)
    elif args.attacker_model is not None:
        cfg = load_config(args.mode).replace(physics=args.physics)
        traj = record_learned_attacker(cfg, args.attacker_model, args.seeds)
    else:
        attack = None if args.attack in ("none", "None", "") else args.attack
        cfg = studies.case_study_config(args.mode, args.protocol, attack=attack,
                                        physics=args.physics)
        if args.ou_rate is not None:
            cfg = with_ou_load(cfg, args.ou_rate)
        traj = record_case(cfg, args.seeds, predictor=args.predictor)
    if args.save_trajectory is not None:
        traj.save(args.save_trajectory)
    lyap = {"auto": None, "always": True, "never": False}[args.lyapunov]
    an = analyse(traj, lyapunov=lyap)
    summ = summarise(an)
    print(format_table([summ]))
    print("\nparts of Delta, sup ||.||: " + ", ".join(
        f"{k} {v:.3g}" for k, v in summ["parts"].items()))
    for line in verdict(summ):
        print("- " + line)
    if args.figure is not None:
        plot(an, args.figure)
    if args.json is not None:
        atomic_write_json(args.json, summ)
    return summ


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
