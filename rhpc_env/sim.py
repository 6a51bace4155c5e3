"""The batched simulator core: B microgrids stepped at once, params apart from state.

``make_params(cfg)`` builds everything that is constant for a scenario (network, dispatch, graph,
protocol, predictor, detectors); ``reset(params, rngs)`` draws one episode per batch member from
that member's own generator; ``step(params, state, ...)`` advances all members by one secondary
step. The state is a plain dataclass of arrays with a leading batch axis, so the PettingZoo env
(B = 1, plus its attack-free twin), the vector envs (B = N) and the scripts share one code path.

One step k -> k + 1 (``../shared/DESIGN.md`` sections 2-4, the paper's Algorithm 1):

1. every DG j broadcasts (x_j(k), its activation flags a^ac_j(k), the stamp k);
2. each link (i <- j) delivers the packet sent at k - tau_ij(k) (tau drawn in whole steps from
   [0, tau_max]) unless it is lost (Bernoulli, alpha); a receiver keeps the freshest packet, so
   an older one arriving late is dropped; false data phi_ij(k) is added to delivered packets on
   compromised links (eq. fdi_model) by the scripted attack and/or an external attacker;
3. where no fresh packet arrived, the predictor's estimate x^_j(k) stands in; the detectors test
   the residual received - predicted on fresh links;
4. the attention scores, the SCADA reference (eq. ref_update) and the protocol (eqs. ctrl_gfl,
   ctrl_gfm) give the next setpoint increments s(k+1); GFL outputs are clipped to their limits;
5. the physics at the load of step k + 1 gives the measured x(k+1): under ``physics:
   quasi_static`` one power flow (DESIGN.md 2); under ``physics: dynamic`` the RMS model of
   :mod:`rhpc_env.grid.dynamics` integrated over the step (DESIGN.md 2b), whose GFLs lag their
   commands inside it. There a GFL's x is its commanded increment s (``control.gfl_x:
   measured``: its output's) and a GFM's x its filtered measured increment (P_m - P_DG) / |P_DG|
   (the same for Q).

All randomness of an episode (load fluctuation, delays, losses, compromised links, attack draws)
is drawn at reset from the member's own generator, so a member's trajectory does not depend on
the rest of the batch. A member whose power flow (or dynamic network solve) fails is frozen
(``alive`` False) and reported.

Performance: a step is a dozen compiled kernels (numba, ``cache=True``), one per stage and each
looping over (member, receiver, sender): the channel (:func:`_deliver`, :func:`_receive`, one
call when there is no scripted attack), the predictor, attention (with its softmax), detectors,
protocol, outputs, power flow and the bookkeeping of step 5 (:func:`_advance`, which also runs
the reference update and the activation flags). Per-call numpy overhead, not arithmetic, was
the cost at small batches (``python -m rhpc_env.lab.bench core``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numba
import numpy as np

from rhpc_env.config import ScenarioConfig
from rhpc_env.control import attention as att
from rhpc_env.control.predictor import Predictor, make_predictor
from rhpc_env.control.protocols import (
    ProtocolParams,
    activation,
    activation_row,
    pinned_count,
    protocol_params,
    reference_row,
    reference_update,
)
from rhpc_env.control.protocols import step as protocol_step
from rhpc_env.cyber.attacks import AttackState, ScriptedAttack, attack_from_scenario
from rhpc_env.cyber.detectors import DetectorState, detect
from rhpc_env.cyber.graph import CommGraph, build_graph
from rhpc_env.grid import dynamics
from rhpc_env.grid.dispatch import Dispatch, dispatch
from rhpc_env.grid.dynamics import DynamicModel, DynamicsOutput, DynamicsState
from rhpc_env.grid.loads import LoadProfile
from rhpc_env.grid.powerflow import FeederModel, PowerFlowResult, build_feeder, solve


@dataclass(frozen=True)
class SimParams:
    """Everything constant over episodes of one scenario."""

    cfg: ScenarioConfig
    feeder: FeederModel
    graph: CommGraph
    dispatch: Dispatch
    protocol: ProtocolParams
    predictor: Predictor
    load: LoadProfile
    attack: ScriptedAttack | None
    p_base: np.ndarray  # (N,) P_DG,i (MW)
    q_base: np.ndarray  # (N,) Q_DG,i (MVAr)
    p_lim: np.ndarray  # (N, 2) physical P limits (MW), +-inf for GFMs
    q_lim: np.ndarray  # (N, 2)
    load_share_p: np.ndarray  # (n_bus,) how the total fluctuation is spread over buses
    load_share_q: np.ndarray
    max_delay: int  # tau_max in whole steps
    pcc_base: np.ndarray  # (2,) |P_pcc,sched|, |Q_pcc,sched| (MW, MVAr)
    pcc_usable: np.ndarray  # (2,) bool: grid-connected and |sched| >= min_base
    sigma: np.ndarray  # (3,) the configured attention sensitivities
    dynamics: DynamicModel | None = None  # the primary dynamics (physics: dynamic), else None

    @property
    def n(self) -> int:
        return self.cfg.n_dg

    @property
    def n_steps(self) -> int:
        return self.cfg.episode_steps


@dataclass
class SimState:
    """The batched state at step k (arrays lead with the batch axis B)."""

    k: np.ndarray  # (B,) int: each member's step (members reset one by one in a vector env)
    x: np.ndarray  # (B, N, 2) measured standardized increments x(k)
    s: np.ndarray  # (B, N, 2) commanded setpoint increments (the controller state)
    ref: np.ndarray  # (B, 2) SCADA reference Delta x^ref(k)
    act: np.ndarray  # (B, N, 2) activation flags a^ac_j(k)
    x_pcc: np.ndarray  # (B, 2) standardized PCC increment
    v: np.ndarray  # (B, n_bus) complex voltages (power-flow warm start)
    # (B, N) what enters the physics, MW / MVAr: the setpoints, GFLs clipped; quasi-static with
    # control.gfl_lag_s also lagged (the lag state); dynamic: the commands its GFLs lag behind
    p_out: np.ndarray
    q_out: np.ndarray
    sent: np.ndarray  # (D + 1, B, N, 2) the last D + 1 broadcasts, ring indexed by k % (D + 1)
    sent_act: np.ndarray  # (D + 1, B, N, 2) their activation flags
    stamp: np.ndarray  # (B, N, N) send step of the freshest packet held (-1: the initial x0)
    held: np.ndarray  # (B, N, N, 2) its value (injection included)
    held_act: np.ndarray  # (B, N, N, 2) its activation flags
    predictor: object
    attention: att.AttentionState
    detectors: DetectorState
    attack: AttackState | None
    compromised: np.ndarray  # (B, N, N) bool
    attacked: np.ndarray  # (B,) bool: the scripted attack and external injections apply
    load_path: np.ndarray  # (B, T + 1, 2) total load fluctuation (MW, MVAr)
    delays: np.ndarray  # (B, T, N, N) int, tau_ij(k) in steps
    lost: np.ndarray  # (B, T, N, N) bool
    pcc_lost: np.ndarray  # (B, T) bool: the PCC measurement is lost at step k
    alive: np.ndarray  # (B,) bool: every power flow so far converged
    grid: PowerFlowResult = field(repr=False, default=None)  # type: ignore[assignment]
    dyn: DynamicsState | None = field(repr=False, default=None)  # physics: dynamic only
    dyn_out: DynamicsOutput | None = field(repr=False, default=None)  # its last network

    @property
    def batch(self) -> int:
        return self.x.shape[0]


@dataclass
class StepInfo:
    """What one step did, for rewards, metrics and ``info`` (arrays lead with B)."""

    grid: PowerFlowResult
    fresh: np.ndarray  # (B, N, N) a new packet arrived
    delivered: np.ndarray  # (B, N, N, 2) true value x_j(k - tau) carried, before phi (where fresh)
    used: np.ndarray  # (B, N, N, 2) the value each receiver used for each neighbour
    predicted: np.ndarray  # (B, N, N, 2) the predictor's estimate
    phi: np.ndarray  # (B, N, N, 2) injection applied
    scores: np.ndarray  # (B, N, N) attention scores
    weights: np.ndarray  # (B, N, N, 2) consensus weights applied
    attention_weights: np.ndarray  # (B, N, N) softmax of the scores over all neighbours
    alarms: dict[str, np.ndarray]  # (B, N, N) bool per detector and 'any'
    residual: np.ndarray  # (B, N, N, 2)
    converged: np.ndarray  # (B,) this step's power flow converged
    dyn_out: DynamicsOutput | None = None  # physics: dynamic, the network at the step's end


def make_params(cfg: ScenarioConfig, predictor: str | Predictor | None = None) -> SimParams:
    """Build the constant part of a scenario (runs the tertiary dispatch once)."""
    feeder = build_feeder(cfg)
    plan = dispatch(cfg, feeder)
    graph = build_graph(cfg)
    p_base, q_base = plan.p_dg_mw, plan.q_dg_mvar
    if isinstance(predictor, Predictor):
        pred = predictor
    else:
        # the LSTM runs on the graph's links only: off them the estimate is never used
        pred = make_predictor(predictor or cfg.control.predictor, links=graph.adj)
    base_p, base_q = feeder.base_p_load_mw, feeder.base_q_load_mvar
    pcc_base = np.abs([plan.p_pcc_mw, plan.q_pcc_mvar])
    return SimParams(
        cfg=cfg, feeder=feeder, graph=graph, dispatch=plan,
        protocol=protocol_params(cfg, graph.adj, p_base, q_base), predictor=pred,
        load=LoadProfile(cfg.load, cfg.dt_s), attack=attack_from_scenario(cfg),
        p_base=p_base, q_base=q_base,
        p_lim=np.array([dg.p_limits for dg in cfg.dgs]),
        q_lim=np.array([dg.q_limits for dg in cfg.dgs]),
        load_share_p=base_p / base_p.sum(), load_share_q=base_q / base_q.sum(),
        max_delay=int(math.floor(cfg.comm.tau_max_s / cfg.dt_s + 1e-9)),
        pcc_base=pcc_base, pcc_usable=(~np.array(cfg.islanded)) & (pcc_base >= cfg.min_base),
        sigma=np.asarray(cfg.control.attention.sigma, dtype=float),
        dynamics=dynamics.build_dynamics(cfg, feeder=feeder) if cfg.physics == "dynamic" else None,
    )


def _draw_compromised(
    params: SimParams, rng: np.random.Generator
) -> np.ndarray:
    """(N, N) bool compromised links: the configured list, or ``per_node`` drawn per receiver."""
    n = params.n
    comp = np.zeros((n, n), dtype=bool)
    names = list(params.graph.names)
    fdi = params.cfg.fdi
    if fdi.links is not None:
        for src, dst in fdi.links:
            comp[names.index(dst), names.index(src)] = True
        return comp & params.graph.adj
    for i in range(n):
        senders = np.flatnonzero(params.graph.adj[i])
        take = min(fdi.per_node, len(senders))
        if take:
            comp[i, rng.choice(senders, size=take, replace=False)] = True
    return comp


def reset(
    params: SimParams,
    rngs: Sequence[np.random.Generator],
    attacked: np.ndarray | None = None,
) -> SimState:
    """Start one episode per generator: draw its randomness, solve the first power flow.

    ``attacked`` (B,) bool marks the members on which injections act (default all); the
    attack-free twin of a member is the same generator's draws with ``attacked`` False.
    """
    cfg, n, t_steps = params.cfg, params.n, params.n_steps
    batch = len(rngs)
    paths, delays, lost, pcc_lost, comp = [], [], [], [], []
    for rng in rngs:
        paths.append(params.load.sample(t_steps, rng))
        delays.append(rng.integers(0, params.max_delay + 1, size=(t_steps, n, n)))
        lost.append(rng.random((t_steps, n, n)) < cfg.comm.loss_prob)
        pcc_lost.append(rng.random(t_steps) < cfg.comm.pcc_loss_prob)
        comp.append(_draw_compromised(params, rng))
    attack = params.attack.reset(batch, n, list(rngs)) if params.attack is not None else None
    p_set = np.tile(params.p_base, (batch, 1))
    q_set = np.tile(params.q_base, (batch, 1))
    load_path = np.stack(paths)
    p_load, q_load = _loads(params, load_path[:, 0])
    if params.dynamics is None:
        grid = solve(params.feeder, p_load, q_load, p_set, q_set)
        dyn_state = dyn_out = None
        p_meas, q_meas = grid.p_dg_mw, grid.q_dg_mvar
    else:  # the equilibrium of the dispatch; x = 0 for GFLs (s = 0), P_m, Q_m for GFMs
        dyn_state, dyn_out = dynamics.initialise(params.dynamics, p_load, q_load, p_set, q_set)
        grid = dynamics.as_powerflow(dyn_out, dyn_state.v, p_load, q_load, p_set, q_set)
        p_meas, q_meas = _gfm_measured(params.dynamics, dyn_state, p_set, q_set)
    x, x_pcc = _increments(params, p_meas, q_meas, grid.p_pcc_mw, grid.q_pcc_mvar)
    s = np.zeros((batch, n, 2))
    act = activation(s, params.protocol)
    adj = params.graph.adj
    d1 = params.max_delay + 1
    held = np.where(adj[None, :, :, None], x[:, None, :, :], 0.0)
    return SimState(
        k=np.zeros(batch, dtype=np.int64), x=x, s=s, ref=np.zeros((batch, 2)), act=act,
        x_pcc=x_pcc, v=grid.v_complex,
        p_out=p_set, q_out=q_set,
        sent=np.repeat(x[None], d1, axis=0), sent_act=np.repeat(act[None], d1, axis=0),
        stamp=np.full((batch, n, n), -1, dtype=np.int64), held=held,
        held_act=np.where(adj[None, :, :, None], act[:, None, :, :], 0.0),
        predictor=params.predictor.init_state((batch, n, n), held),
        attention=att.init_attention(x, adj, cfg.control.attention, fill=True),
        detectors=DetectorState.zeros(batch, n), attack=attack,
        compromised=np.stack(comp),
        attacked=np.ones(batch, dtype=bool) if attacked is None else np.asarray(attacked, bool),
        load_path=load_path, delays=np.stack(delays), lost=np.stack(lost),
        pcc_lost=np.stack(pcc_lost), alive=grid.converged.copy(), grid=grid, dyn=dyn_state,
        dyn_out=dyn_out,
    )


def reset_members(
    params: SimParams,
    state: SimState,
    mask: np.ndarray,
    rngs: Sequence[np.random.Generator],
    attacked: np.ndarray | None = None,
) -> SimState:
    """``state`` with the members where ``mask`` (B,) restarted from ``rngs`` (one per True).

    The restarted rows are exactly what :func:`reset` gives for those generators, so a member's
    trajectory is the same whether it runs alone or in a batch that resets it mid-way.
    """
    mask = np.asarray(mask, dtype=bool)
    if len(rngs) != int(mask.sum()):
        raise ValueError(f"need one generator per restarted member ({mask.sum()}), got {len(rngs)}")
    new = reset(params, rngs, attacked=None if attacked is None else attacked[mask])

    def rows(old: np.ndarray, fresh: np.ndarray, axis: int = 0) -> np.ndarray:
        out = old.copy()
        index = (slice(None),) * axis + (mask,)
        out[index] = fresh
        return out

    changes = {name: rows(getattr(state, name), getattr(new, name)) for name in (
        "k", "x", "s", "ref", "act", "x_pcc", "v", "p_out", "q_out", "stamp", "held", "held_act",
        "compromised", "attacked", "load_path", "delays", "lost", "pcc_lost", "alive",
    )}
    for name in ("grid", "dyn", "dyn_out"):
        changes[name] = _splice_rows(getattr(state, name), getattr(new, name), mask)
    changes["sent"] = rows(state.sent, new.sent, axis=1)
    changes["sent_act"] = rows(state.sent_act, new.sent_act, axis=1)
    changes["predictor"] = state.predictor.where(mask, _spread_rows(new.predictor, mask))
    fresh_att = att.init_attention(state.x, params.graph.adj, params.cfg.control.attention,
                                   fill=True)
    fresh_att = replace(fresh_att, **{
        f: rows(getattr(fresh_att, f), getattr(new.attention, f), axis=1 if "hist" in f else 0)
        for f in ("recv_hist", "own_hist", "recv_ema", "own_ema", "scores")})
    changes["attention"] = att.reset_rows(state.attention, mask, fresh_att)
    changes["detectors"] = DetectorState(g=rows(state.detectors.g, new.detectors.g),
                                         low_count=rows(state.detectors.low_count,
                                                        new.detectors.low_count))
    if state.attack is not None:
        changes["attack"] = replace(state.attack, **{
            f: rows(getattr(state.attack, f), getattr(new.attack, f))
            for f in ("sign", "phase", "buffer") if getattr(state.attack, f) is not None})
    return replace(state, **changes)


def _splice_rows(old, fresh, mask: np.ndarray):
    """A copy of the dataclass ``old`` (batch-first arrays) with ``fresh``'s rows at the True
    places of ``mask``; integer fields (iteration counts) take the larger. None stays None."""
    if old is None:
        return None
    out = {}
    for f in dataclasses.fields(old):
        a, b = getattr(old, f.name), getattr(fresh, f.name)
        if isinstance(a, np.ndarray):
            a = a.copy()
            a[mask] = b
            out[f.name] = a
        else:
            out[f.name] = max(a, b)
    return replace(old, **out)


def _spread_rows(small, mask: np.ndarray):
    """A predictor state of the full batch holding ``small``'s rows at the True places of mask."""
    out = {}
    for f in dataclasses.fields(small):
        a = getattr(small, f.name)
        if a is None:
            continue
        full = np.zeros((len(mask),) + a.shape[1:], dtype=a.dtype)
        full[mask] = a
        out[f.name] = full
    return replace(small, **out)


@numba.njit(cache=True)
def _spread_load(total, bb, base_p, share_p, base_q, share_q, p_load,
                 q_load):  # pragma: no cover (compiled)
    """Row bb of the bus loads: the forecast plus the total fluctuation (B, 2) spread by share."""
    for j in range(base_p.shape[0]):
        p_load[bb, j] = base_p[j] + total[bb, 0] * share_p[j]
        q_load[bb, j] = base_q[j] + total[bb, 1] * share_q[j]


@numba.njit(cache=True)
def _load_kernel(total, base_p, share_p, base_q, share_q):  # pragma: no cover (compiled)
    b, n_bus = total.shape[0], base_p.shape[0]
    p_load = np.empty((b, n_bus))
    q_load = np.empty((b, n_bus))
    for bb in range(b):
        _spread_load(total, bb, base_p, share_p, base_q, share_q, p_load, q_load)
    return p_load, q_load


def _loads(params: SimParams, total: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bus loads (B, n_bus) P and Q at the total fluctuation ``total`` (B, 2)."""
    feeder = params.feeder
    return _load_kernel(np.ascontiguousarray(total, dtype=float), feeder.base_p_load_mw,
                        params.load_share_p, feeder.base_q_load_mvar, params.load_share_q)


def _gfm_measured(
    model: DynamicModel, state: DynamicsState, p_dg: np.ndarray, q_dg: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(B, N) P and Q whose increments are the controller's x under physics: dynamic: the GFMs'
    filtered P_m, Q_m in their columns, ``p_dg`` / ``q_dg`` in the others."""
    p, q = p_dg.copy(), q_dg.copy()
    p[:, model.gfm_dg] = state.p_m_mw
    q[:, model.gfm_dg] = state.q_m_mvar
    return p, q


@numba.njit(cache=True)
def _increment_row(p_dg, q_dg, p_pcc, q_pcc, bb, p_base, q_base, plan_p, plan_q, pcc_usable,
                   pcc_base, x, x_pcc):  # pragma: no cover (compiled)
    """Row bb of x (B, N, 2) = (output - base) / |base| and of x_pcc (B, 2)."""
    for i in range(p_dg.shape[1]):
        x[bb, i, 0] = (p_dg[bb, i] - p_base[i]) / abs(p_base[i])
        x[bb, i, 1] = (q_dg[bb, i] - q_base[i]) / abs(q_base[i])
    dev = (p_pcc[bb] - plan_p, q_pcc[bb] - plan_q)
    for m in range(2):
        x_pcc[bb, m] = dev[m] / max(pcc_base[m], 1e-12) if pcc_usable[m] else 0.0


@numba.njit(cache=True)
def _increments_kernel(p_dg, q_dg, p_pcc, q_pcc, p_base, q_base, plan_p, plan_q, pcc_usable,
                       pcc_base):  # pragma: no cover (compiled)
    b, n = p_dg.shape
    x = np.empty((b, n, 2))
    x_pcc = np.empty((b, 2))
    for bb in range(b):
        _increment_row(p_dg, q_dg, p_pcc, q_pcc, bb, p_base, q_base, plan_p, plan_q, pcc_usable,
                       pcc_base, x, x_pcc)
    return x, x_pcc


@numba.njit(cache=True)
def _advance(k, alive, converged, p_dg, q_dg, p_pcc, q_pcc, v_next, p_base, q_base, plan_p,
             plan_q, pcc_usable, pcc_base, x, s, s_next, ref, x_pcc, a_pcc, pinned, v, activate,
             lo, hi, tol, is_gfm, commanded):  # pragma: no cover (compiled)
    """Steps 4-5's bookkeeping: the SCADA reference ref(k+1) (eq. ref_update, from x(k)), the
    activation flags of s(k+1), k + 1, and where the member's power flow converged (and all
    before did) the measured x(k+1), x_pcc and voltages and the new s and ref; elsewhere the old
    ones. With ``commanded`` (physics: dynamic, control.gfl_x commanded) a GFL's x(k+1) is its
    s(k+1). Also returns |N0|
    (the reference needs a pinned GFM)."""
    b = k.shape[0]
    ok = np.empty(b, dtype=np.bool_)
    act = np.ones(s_next.shape)
    ref_next = np.empty((b, 2))
    out = (x.copy(), s.copy(), ref.copy(), x_pcc.copy(), v.copy())
    for bb in range(b):
        reference_row(x, x_pcc, a_pcc, pinned, bb, ref_next)
        if activate:
            activation_row(s_next, bb, lo, hi, tol, is_gfm, act)
        ok[bb] = converged[bb] and alive[bb]
        if ok[bb]:
            _increment_row(p_dg, q_dg, p_pcc, q_pcc, bb, p_base, q_base, plan_p, plan_q,
                           pcc_usable, pcc_base, out[0], out[3])
            if commanded:
                for i in range(is_gfm.shape[0]):
                    if not is_gfm[i]:
                        for m in range(2):
                            out[0][bb, i, m] = s_next[bb, i, m]
            out[1][bb] = s_next[bb]
            out[2][bb] = ref_next[bb]
            out[4][bb] = v_next[bb]
    return (k + 1, ok) + out + (act, pinned_count(pinned))


def _increments(
    params: SimParams, p_dg: np.ndarray, q_dg: np.ndarray, p_pcc: np.ndarray, q_pcc: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Measured x (B, N, 2) = (output - base) / |base|, and the PCC's x_pcc (B, 2)."""
    plan = params.dispatch
    return _increments_kernel(p_dg, q_dg, p_pcc, q_pcc, params.p_base, params.q_base,
                              float(plan.p_pcc_mw), float(plan.q_pcc_mvar), params.pcc_usable,
                              params.pcc_base)


@numba.njit(cache=True)
def _deliver(k, x, act, sent, sent_act, delays, lost, pcc_lost, load_path, stamp, adj,
             compromised, attacked, pcc_usable, n_steps, base_p, share_p, base_q,
             share_q):  # pragma: no cover (compiled)
    """Steps 1-2 of the channel: broadcast x(k) into the ring, deliver on each link the packet
    sent at k - tau unless lost. Returns the new rings, the delivered true values and flags
    (B, N, N, 2), fresh (a packet newer than the one held arrived) and its send step (B, N, N),
    the attack's targets (compromised links of attacked members), the PCC flag A_pcc (B,) and
    the next step's bus loads (B, n_bus) P and Q. Past the horizon the last draws repeat."""
    d1, b, n = sent.shape[0], sent.shape[1], sent.shape[2]
    new_sent = sent.copy()
    new_act = sent_act.copy()
    value = np.empty((b, n, n, 2))
    flags = np.empty((b, n, n, 2))
    fresh = np.empty((b, n, n), dtype=np.bool_)
    sent_at = np.empty((b, n, n), dtype=np.int64)
    target = np.empty((b, n, n), dtype=np.bool_)
    a_pcc = np.empty(b)
    total = np.empty((b, 2))
    p_load = np.empty((b, base_p.shape[0]))
    q_load = np.empty((b, base_p.shape[0]))
    for bb in range(b):
        kb = k[bb]
        t = min(kb, n_steps - 1)
        here = kb % d1
        for j in range(n):
            for m in range(2):
                new_sent[here, bb, j, m] = x[bb, j, m]
                new_act[here, bb, j, m] = act[bb, j, m]
        for i in range(n):
            for j in range(n):
                tau = min(delays[bb, t, i, j], kb)
                at = kb - tau
                slot = here - tau if tau <= here else (here - tau + d1 if tau < d1 else at % d1)
                for m in range(2):
                    value[bb, i, j, m] = new_sent[slot, bb, j, m]
                    flags[bb, i, j, m] = new_act[slot, bb, j, m]
                fresh[bb, i, j] = adj[i, j] and not lost[bb, t, i, j] and at > stamp[bb, i, j]
                sent_at[bb, i, j] = at
                target[bb, i, j] = compromised[bb, i, j] and attacked[bb]
        a_pcc[bb] = 1.0 if pcc_usable and not pcc_lost[bb, t] else 0.0
        for m in range(2):
            total[bb, m] = load_path[bb, min(kb + 1, n_steps), m]
        _spread_load(total, bb, base_p, share_p, base_q, share_q, p_load, q_load)
    return new_sent, new_act, value, flags, fresh, sent_at, target, a_pcc, p_load, q_load


@numba.njit(cache=True)
def _receive(value, flags, fresh, sent_at, target, scripted, injection, hold, held, held_act,
             stamp, predicted, adj):  # pragma: no cover (compiled)
    """Steps 2-3: false data phi (the scripted and the external injection on targeted links,
    on fresh packets only) is added to the delivered values; fresh packets replace the held ones;
    the value used is the received one where fresh, else the predictor's estimate (0 off adj);
    the residual received - predicted where fresh, else 0. ``scripted`` / ``injection`` / ``hold``
    of size 0 stand for none; on targeted links where ``hold`` (B, N, N) is set, the external
    injection is added to the value held (the last one received) instead of the delivered one,
    so phi = held + injection - delivered."""
    b, n = fresh.shape[0], fresh.shape[1]
    has_scripted, has_injection = scripted.size > 0, injection.size > 0
    has_hold = hold.size > 0
    phi = np.empty((b, n, n, 2))
    new_held = np.empty((b, n, n, 2))
    new_flags = np.empty((b, n, n, 2))
    new_stamp = np.empty((b, n, n), dtype=np.int64)
    used = np.empty((b, n, n, 2))
    residual = np.empty((b, n, n, 2))
    for bb in range(b):
        for i in range(n):
            for j in range(n):
                f = fresh[bb, i, j]
                new_stamp[bb, i, j] = sent_at[bb, i, j] if f else stamp[bb, i, j]
                for m in range(2):
                    p = 0.0
                    if has_scripted:
                        p = p + scripted[bb, i, j, m]
                    if has_injection and target[bb, i, j]:
                        p = p + injection[bb, i, j, m]
                        if has_hold and hold[bb, i, j]:
                            p = p + held[bb, i, j, m] - value[bb, i, j, m]
                    p = p if f else 0.0
                    received = value[bb, i, j, m] + p
                    estimate = predicted[bb, i, j, m]
                    phi[bb, i, j, m] = p
                    new_held[bb, i, j, m] = received if f else held[bb, i, j, m]
                    new_flags[bb, i, j, m] = flags[bb, i, j, m] if f else held_act[bb, i, j, m]
                    used[bb, i, j, m] = (received if f else estimate) if adj[i, j] else 0.0
                    residual[bb, i, j, m] = received - estimate if f else 0.0
    return phi, new_held, new_flags, new_stamp, used, residual


@numba.njit(cache=True)
def _outputs_kernel(s_next, p_base, q_base, p_lim, q_lim, p_prev, q_prev, alpha,
                    is_gfm):  # pragma: no cover (compiled)
    """DG injections (MW, MVAr) from s(k+1): clipped to the limits, GFLs lagged by alpha."""
    b, n = p_prev.shape
    p_cmd = np.empty((b, n))
    q_cmd = np.empty((b, n))
    for bb in range(b):
        for i in range(n):
            p = p_base[i] + s_next[bb, i, 0] * abs(p_base[i])
            q = q_base[i] + s_next[bb, i, 1] * abs(q_base[i])
            p = min(max(p, p_lim[i, 0]), p_lim[i, 1]) if p == p else p  # np.clip keeps NaN
            q = min(max(q, q_lim[i, 0]), q_lim[i, 1]) if q == q else q
            if alpha >= 0 and not is_gfm[i]:
                p = p_prev[bb, i] + alpha * (p - p_prev[bb, i])
                q = q_prev[bb, i] + alpha * (q - q_prev[bb, i])
            p_cmd[bb, i] = p
            q_cmd[bb, i] = q
    return p_cmd, q_cmd


@numba.njit(cache=True)
def _channel(k, x, act, sent, sent_act, delays, lost, pcc_lost, load_path, stamp, adj,
             compromised, attacked, pcc_usable, n_steps, base_p, share_p, base_q, share_q,
             injection, hold, held, held_act, predicted):  # pragma: no cover (compiled)
    """:func:`_deliver` and :func:`_receive` in one call, for the runs without a scripted
    attack (nothing needs the delivered values in between)."""
    sent, sent_act, value, flags, fresh, sent_at, target, a_pcc, p_load, q_load = _deliver(
        k, x, act, sent, sent_act, delays, lost, pcc_lost, load_path, stamp, adj, compromised,
        attacked, pcc_usable, n_steps, base_p, share_p, base_q, share_q)
    phi, held, held_act, stamp, used, residual = _receive(
        value, flags, fresh, sent_at, target, _NONE4, injection, hold, held, held_act, stamp,
        predicted, adj)
    return (sent, sent_act, value, fresh, a_pcc, p_load, q_load, phi, held, held_act, stamp,
            used, residual)


_NONE4 = np.zeros((0, 0, 0, 0))
_NONE3 = np.zeros((0, 0, 0), dtype=np.bool_)


def step(
    params: SimParams,
    state: SimState,
    injection: np.ndarray | None = None,
    sigma: np.ndarray | None = None,
    hold: np.ndarray | None = None,
) -> tuple[SimState, StepInfo]:
    """Advance every member one secondary step.

    ``injection`` (B, N, N, 2): extra false data phi (x units) from an external attacker, added on
    compromised links of attacked members (on top of the scripted attack, if any). ``hold``
    (B, N, N) bool, with ``injection``: on the links where set, the injection is added to the
    value the receiver holds (its last received one) instead of to the delivered packet, so that
    an injection of 0 holds the received value (the attacker writes the packet). ``sigma``:
    attention sensitivities, (3,), (B, 3) or (B, N, 3) (default: the config's).
    """
    cfg, adj, feeder = params.cfg, params.graph.adj, params.feeder
    k = state.k
    if injection is None:
        injection = _NONE4
    else:
        injection = np.ascontiguousarray(injection, dtype=float)
        if injection.shape != state.held.shape:
            injection = np.ascontiguousarray(np.broadcast_to(injection, state.held.shape))
    if hold is None or injection.size == 0:
        hold = _NONE3
    else:
        hold = np.ascontiguousarray(np.broadcast_to(np.asarray(hold, dtype=bool),
                                                    state.held.shape[:3]))
    predicted = params.predictor.predict(state.predictor)  # read-only, kept as such in StepInfo
    estimate = np.ascontiguousarray(predicted, dtype=float)
    channel = (k, state.x, state.act, state.sent, state.sent_act, state.delays, state.lost,
               state.pcc_lost, state.load_path, state.stamp, adj, state.compromised,
               state.attacked, bool(params.pcc_usable[0]), cfg.episode_steps,
               feeder.base_p_load_mw, params.load_share_p, feeder.base_q_load_mvar,
               params.load_share_q)

    # 1. broadcast; 2. channel: the packet sent at k - tau arrives unless lost; keep the
    # freshest; false data on delivered packets of compromised links (attacked members only);
    # 3. the predictor fills lost packets, the residual received - predicted on fresh ones.
    attack_state = state.attack
    if params.attack is None:
        (sent, sent_act, value, fresh, a_pcc, p_load, q_load, phi, held, held_act, stamp, used,
         residual) = _channel(*channel, injection, hold, state.held, state.held_act,
                              estimate)
    else:
        sent, sent_act, value, flags, fresh, sent_at, target, a_pcc, p_load, q_load = _deliver(
            *channel)
        attack_state, scripted = params.attack.inject(attack_state, k, k * cfg.dt_s, value,
                                                      target)
        phi, held, held_act, stamp, used, residual = _receive(
            value, flags, fresh, sent_at, target, np.ascontiguousarray(scripted, dtype=float),
            injection, hold, state.held, state.held_act, state.stamp, estimate, adj)
    pred_state = params.predictor.update(state.predictor, used, fresh)

    # 4. attention, reference, protocol
    att_state, scores, a_weights = att.update_with_weights(
        state.attention, used, state.x, fresh, adj, cfg.control.attention,
        params.sigma if sigma is None else sigma,
    )
    det_state, alarms = detect(state.detectors, residual, fresh, a_weights, adj, cfg.detectors)
    s_next, weights = protocol_step(
        params.protocol, state.x, state.s, used, scores, held_act, state.ref
    )

    # 5. physical outputs and the physics over the step at the next step's load
    p_out, q_out = _outputs(params, state, s_next)
    model = params.dynamics
    if model is None:
        grid = solve(feeder, p_load, q_load, p_out, q_out, state.v)
        dyn_state = dyn_out = None
        p_meas, q_meas = grid.p_dg_mw, grid.q_dg_mvar
    else:
        dyn_state, dyn_out = dynamics.step(model, state.dyn, p_load, q_load, p_out, q_out)
        grid = dynamics.as_powerflow(dyn_out, dyn_state.v, p_load, q_load, p_out, q_out)
        p_meas, q_meas = _gfm_measured(model, dyn_state, grid.p_dg_mw, grid.q_dg_mvar)
    plan, protocol = params.dispatch, params.protocol
    k_next, ok, x, s, ref, x_pcc, v, act, n0 = _advance(
        k, state.alive, grid.converged, p_meas, q_meas, grid.p_pcc_mw,
        grid.q_pcc_mvar, grid.v_complex, params.p_base, params.q_base, float(plan.p_pcc_mw),
        float(plan.q_pcc_mvar), params.pcc_usable, params.pcc_base, state.x, state.s, s_next,
        state.ref, state.x_pcc, a_pcc, protocol.pinned, state.v,
        protocol.kind != "traditional", protocol.lo, protocol.hi, protocol.boundary_tol,
        protocol.is_gfm, model is not None and params.cfg.control.gfl_x == "commanded")
    if n0 == 0:
        reference_update(state.x, state.x_pcc, a_pcc, protocol.pinned)  # raises: N0 is empty
    if dyn_state is not None and not ok.all():  # a failed row keeps its last good state
        dyn_state = _where_rows(ok, dyn_state, state.dyn)
    new_state = SimState(
        k=k_next, x=x, s=s, ref=ref, act=act, x_pcc=x_pcc, v=v,
        p_out=p_out, q_out=q_out, sent=sent, sent_act=sent_act, stamp=stamp, held=held,
        held_act=held_act, predictor=pred_state, attention=att_state, detectors=det_state,
        attack=attack_state, compromised=state.compromised, attacked=state.attacked,
        load_path=state.load_path, delays=state.delays, lost=state.lost,
        pcc_lost=state.pcc_lost, alive=ok, grid=grid, dyn=dyn_state, dyn_out=dyn_out,
    )
    info = StepInfo(
        grid=grid, fresh=fresh, delivered=value, used=used, predicted=predicted, phi=phi,
        scores=scores,
        weights=weights, attention_weights=a_weights, alarms=alarms, residual=residual,
        converged=grid.converged, dyn_out=dyn_out,
    )
    return new_state, info


def _where_rows(ok: np.ndarray, new: DynamicsState, old: DynamicsState) -> DynamicsState:
    """``new``'s rows where ``ok`` (B,), ``old``'s elsewhere."""
    return DynamicsState(**{
        f.name: np.where(ok.reshape((-1,) + (1,) * (getattr(new, f.name).ndim - 1)),
                         getattr(new, f.name), getattr(old, f.name))
        for f in dataclasses.fields(DynamicsState)})


def _outputs(params: SimParams, state: SimState, s_next: np.ndarray) -> tuple[np.ndarray, ...]:
    """DG injections for the physics: setpoints from s(k+1); GFLs clipped (and lagged by
    ``control.gfl_lag_s``, which is 0 under physics: dynamic, its lag being inside)."""
    lag = params.cfg.control.gfl_lag_s
    alpha = min(1.0, params.cfg.dt_s / lag) if lag > 0 else -1.0  # -1: no lag
    return _outputs_kernel(s_next, params.p_base, params.q_base, params.p_lim, params.q_lim,
                           state.p_out, state.q_out, alpha, params.feeder.is_gfm)


def rngs_from_seeds(seeds: Sequence[int]) -> list[np.random.Generator]:
    """One generator per seed (numpy's default PCG64)."""
    return [np.random.default_rng(seed) for seed in seeds]


def attack_free_trajectories(
    cfg: ScenarioConfig, seeds: Sequence[int], n_steps: int
) -> np.ndarray:
    """(n_runs, n_steps + 1, N, 2) broadcast increments x_j(k) of attack-free runs (hold predictor).

    Used to train the LSTM predictor and to calibrate the detectors: no injection, the
    scenario's delays and packet losses, its load profile.
    """
    cfg = replace(cfg, episode_steps=max(cfg.episode_steps, n_steps),
                  fdi=replace(cfg.fdi, attack=None))
    params = make_params(cfg, predictor="hold")
    state = reset(params, rngs_from_seeds(seeds), attacked=np.zeros(len(seeds), dtype=bool))
    out = [state.x]
    for _ in range(n_steps):
        state, _ = step(params, state)
        out.append(state.x)
    return np.stack(out, axis=1)
