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
5. the power flow at the load of step k + 1 gives the measured x(k+1).

All randomness of an episode (load fluctuation, delays, losses, compromised links, attack draws)
is drawn at reset from the member's own generator, so a member's trajectory does not depend on
the rest of the batch. A member whose power flow fails is frozen (``alive`` False) and reported.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from rhpc_env.config import ScenarioConfig
from rhpc_env.control import attention as att
from rhpc_env.control.predictor import Predictor, make_predictor
from rhpc_env.control.protocols import (
    ProtocolParams,
    activation,
    protocol_params,
    reference_update,
)
from rhpc_env.control.protocols import step as protocol_step
from rhpc_env.cyber.attacks import AttackState, ScriptedAttack, attack_from_scenario
from rhpc_env.cyber.detectors import DetectorState, detect
from rhpc_env.cyber.graph import CommGraph, build_graph
from rhpc_env.grid.dispatch import Dispatch, dispatch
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
    p_out: np.ndarray  # (B, N) GFL output before the power flow (lag state), MW
    q_out: np.ndarray  # (B, N)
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

    @property
    def batch(self) -> int:
        return self.x.shape[0]


@dataclass
class StepInfo:
    """What one step did, for rewards, metrics and ``info`` (arrays lead with B)."""

    grid: PowerFlowResult
    fresh: np.ndarray  # (B, N, N) a new packet arrived
    used: np.ndarray  # (B, N, N, 2) the value each receiver used for each neighbour
    predicted: np.ndarray  # (B, N, N, 2) the predictor's estimate
    phi: np.ndarray  # (B, N, N, 2) injection applied
    scores: np.ndarray  # (B, N, N) attention scores
    weights: np.ndarray  # (B, N, N, 2) consensus weights applied
    attention_weights: np.ndarray  # (B, N, N) softmax of the scores over all neighbours
    alarms: dict[str, np.ndarray]  # (B, N, N) bool per detector and 'any'
    residual: np.ndarray  # (B, N, N, 2)
    converged: np.ndarray  # (B,) this step's power flow converged


def make_params(cfg: ScenarioConfig, predictor: str | Predictor | None = None) -> SimParams:
    """Build the constant part of a scenario (runs the tertiary dispatch once)."""
    feeder = build_feeder(cfg)
    plan = dispatch(cfg, feeder)
    graph = build_graph(cfg)
    p_base, q_base = plan.p_dg_mw, plan.q_dg_mvar
    if isinstance(predictor, Predictor):
        pred = predictor
    else:
        pred = make_predictor(predictor or cfg.control.predictor)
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
    grid = _power_flow(params, load_path[:, 0], p_set, q_set, None)
    x, x_pcc = _increments(params, grid)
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
        pcc_lost=np.stack(pcc_lost), alive=grid.converged.copy(), grid=grid,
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


def _power_flow(
    params: SimParams, total: np.ndarray, p_set: np.ndarray, q_set: np.ndarray,
    v_start: np.ndarray | None,
) -> PowerFlowResult:
    """Power flow at the total fluctuation ``total`` (B, 2) spread over the load buses."""
    feeder = params.feeder
    p_load = feeder.base_p_load_mw + total[:, :1] * params.load_share_p
    q_load = feeder.base_q_load_mvar + total[:, 1:] * params.load_share_q
    return solve(feeder, p_load, q_load, p_set, q_set, v_start)


def _increments(params: SimParams, grid: PowerFlowResult) -> tuple[np.ndarray, np.ndarray]:
    """Measured x (B, N, 2) = (output - base) / |base|, and the PCC's x_pcc (B, 2)."""
    x = np.stack([(grid.p_dg_mw - params.p_base) / np.abs(params.p_base),
                  (grid.q_dg_mvar - params.q_base) / np.abs(params.q_base)], axis=-1)
    plan = params.dispatch
    dev = np.stack([grid.p_pcc_mw - plan.p_pcc_mw, grid.q_pcc_mvar - plan.q_pcc_mvar], axis=-1)
    x_pcc = np.where(params.pcc_usable, dev / np.maximum(params.pcc_base, 1e-12), 0.0)
    return x, x_pcc


def step(
    params: SimParams,
    state: SimState,
    injection: np.ndarray | None = None,
    sigma: np.ndarray | None = None,
) -> tuple[SimState, StepInfo]:
    """Advance every member one secondary step.

    ``injection`` (B, N, N, 2): extra false data phi (x units) from an external attacker, added on
    compromised links of attacked members (on top of the scripted attack, if any). ``sigma``:
    attention sensitivities, (3,), (B, 3) or (B, N, 3) (default: the config's).
    """
    cfg, adj = params.cfg, params.graph.adj
    k, batch = state.k, state.batch
    d1 = params.max_delay + 1
    rows = np.arange(batch)
    t_idx = np.minimum(k, params.n_steps - 1)  # past the horizon the last draws repeat

    # 1. broadcast
    sent = state.sent.copy()
    sent_act = state.sent_act.copy()
    sent[k % d1, rows] = state.x
    sent_act[k % d1, rows] = state.act

    # 2. channel: the packet sent at k - tau arrives unless lost; keep the freshest.
    k3 = k[:, None, None]
    tau = np.minimum(state.delays[rows, t_idx], k3)  # (B, N, N)
    slot = (k3 - tau) % d1
    j_idx = np.arange(params.n)[None, None, :]
    value = sent[slot, rows[:, None, None], j_idx]  # (B, N, N, 2): x_j(k - tau_ij) at i
    flags = sent_act[slot, rows[:, None, None], j_idx]
    fresh = adj[None] & ~state.lost[rows, t_idx] & (k3 - tau > state.stamp)

    # FDI on delivered packets of compromised links (attacked members only).
    t = k * cfg.dt_s
    phi = np.zeros_like(value)
    attack_state = state.attack
    target = state.compromised & state.attacked[:, None, None]
    if params.attack is not None:
        attack_state, scripted = params.attack.inject(attack_state, k, t, value, target)
        phi = phi + scripted
    if injection is not None:
        phi = phi + np.where(target[..., None], injection, 0.0)
    phi = np.where(fresh[..., None], phi, 0.0)
    received = value + phi
    held = np.where(fresh[..., None], received, state.held)
    held_act = np.where(fresh[..., None], flags, state.held_act)
    stamp = np.where(fresh, k3 - tau, state.stamp)

    # 3. predictor fills lost packets; detectors test received - predicted.
    predicted = params.predictor.predict(state.predictor)
    used = np.where(fresh[..., None], received, predicted)
    used = np.where(adj[None, :, :, None], used, 0.0)
    residual = np.where(fresh[..., None], received - predicted, 0.0)
    pred_state = params.predictor.update(state.predictor, used, fresh)

    # 4. attention, reference, protocol
    att_state, scores = att.update(
        state.attention, used, state.x, fresh, adj, cfg.control.attention,
        params.sigma if sigma is None else sigma,
    )
    a_weights = att.attention_weights(scores, adj)
    det_state, alarms = detect(state.detectors, residual, fresh, a_weights, adj, cfg.detectors)
    s_next, weights = protocol_step(
        params.protocol, state.x, state.s, used, scores, held_act, state.ref
    )
    a_pcc = (params.pcc_usable[0] & ~state.pcc_lost[rows, t_idx]).astype(float)
    ref_next = reference_update(state.x, state.x_pcc, a_pcc, params.protocol.pinned)

    # 5. physical outputs and the power flow at the next step's load
    p_out, q_out = _outputs(params, state, s_next)
    total = state.load_path[rows, np.minimum(k + 1, params.n_steps)]
    grid = _power_flow(params, total, p_out, q_out, state.v)
    ok = grid.converged & state.alive
    x_next, x_pcc = _increments(params, grid)
    keep = ok[:, None, None]
    new_state = replace(
        state, k=k + 1,
        x=np.where(keep, x_next, state.x), s=np.where(keep, s_next, state.s),
        ref=np.where(ok[:, None], ref_next, state.ref),
        act=activation(s_next, params.protocol),
        x_pcc=np.where(ok[:, None], x_pcc, state.x_pcc),
        v=np.where(ok[:, None], grid.v_complex, state.v),
        p_out=p_out, q_out=q_out, sent=sent, sent_act=sent_act, stamp=stamp, held=held,
        held_act=held_act, predictor=pred_state, attention=att_state, detectors=det_state,
        attack=attack_state, alive=ok, grid=grid,
    )
    info = StepInfo(
        grid=grid, fresh=fresh, used=used, predicted=predicted, phi=phi, scores=scores,
        weights=weights, attention_weights=a_weights, alarms=alarms, residual=residual,
        converged=grid.converged,
    )
    return new_state, info


def _outputs(params: SimParams, state: SimState, s_next: np.ndarray) -> tuple[np.ndarray, ...]:
    """DG injections for the power flow: setpoints from s(k+1); GFLs clipped (and lagged)."""
    p_cmd = params.p_base + s_next[..., 0] * np.abs(params.p_base)
    q_cmd = params.q_base + s_next[..., 1] * np.abs(params.q_base)
    p_cmd = np.clip(p_cmd, params.p_lim[:, 0], params.p_lim[:, 1])
    q_cmd = np.clip(q_cmd, params.q_lim[:, 0], params.q_lim[:, 1])
    lag = params.cfg.control.gfl_lag_s
    if lag > 0:
        alpha = min(1.0, params.cfg.dt_s / lag)
        gfl = ~params.feeder.is_gfm
        p_cmd = np.where(gfl, state.p_out + alpha * (p_cmd - state.p_out), p_cmd)
        q_cmd = np.where(gfl, state.q_out + alpha * (q_cmd - state.q_out), q_cmd)
    return p_cmd, q_cmd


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
