"""The batched simulator: B microgrids stepped at once, params apart from state (orchestration).

``make_params(cfg)`` builds what is constant for a scenario (network, dispatch, graph, protocol,
predictor, detectors, physics); ``reset(params, rngs)`` draws one episode per member from that
member's own generator; ``step(params, state, ...)`` advances every member one secondary step.
The state is a dataclass of arrays with a leading batch axis, so the PettingZoo env (B = 1 plus
its attack-free twin), the vector envs (B = N) and the scripts share one code path. This module
only wires the stages of a step k -> k + 1 (``../shared/DESIGN.md`` sections 2-4, the paper's
Algorithm 1); each is owned elsewhere:

1. every DG j broadcasts (x_j(k), its activation flags a^ac_j(k), the stamp k), and
2. each link (i <- j) delivers the packet sent at k - tau_ij(k) unless it is lost; a receiver
   keeps the freshest; false data phi_ij(k) is added to the fresh packets of compromised links
   of attacked members (:mod:`rhpc_env.cyber.channel`; the links: :mod:`rhpc_env.cyber.targets`;
   the scripted injection: :mod:`rhpc_env.cyber.attacks`, an external one: ``injection``);
3. where no fresh packet arrived the predictor's estimate x^_j(k) stands in
   (:mod:`rhpc_env.control.predictor`); the detectors test the residual received - predicted
   (:mod:`rhpc_env.cyber.detectors`);
4. the attention scores (:mod:`rhpc_env.control.attention`), the protocol (eqs. ctrl_gfl,
   ctrl_gfm), the SCADA reference (eq. ref_update) and the activation flags of s(k+1)
   (:mod:`rhpc_env.control.protocols`, one call) give the next setpoint increments s(k+1);
5. the DG setpoints of s(k+1) and the bus loads of step k + 1 (:mod:`rhpc_env.grid.dispatch`,
   :mod:`rhpc_env.grid.loads`) enter the physics, :mod:`rhpc_env.grid.physics` (``physics:
   quasi_static``, one power flow, or ``dynamic``, the RMS model, whose GFLs lag their commands
   and whose GFL x is then the commanded s under ``control.gfl_x: commanded``); the measured
   x(k+1) = (output - base) / |base| (:mod:`rhpc_env.grid.dispatch`) and the bookkeeping of
   :func:`_accept` (here) close the step.

All randomness of an episode (load fluctuation, channel draws, compromised links, attack draws)
is drawn at reset from the member's own generator, in that order, so a member's trajectory does
not depend on the rest of the batch. A member whose network solve fails is frozen (``alive``
False) and reported. A step is a few compiled kernels (numba, ``cache=True``), one per stage,
each taking a few grouped arrays built once in the params (per-call overhead, not arithmetic, is
the cost at small batches: ``python -m rhpc_env.lab.bench core``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import numba
import numpy as np

from rhpc_env.arrays import splice, splice_fields, spread_fields
from rhpc_env.config import ScenarioConfig, build_graph
from rhpc_env.control import attention as att
from rhpc_env.control import protocols
from rhpc_env.control.predictor import Predictor, make_predictor
from rhpc_env.control.protocols import ProtocolParams, activation, protocol_params
from rhpc_env.cyber import channel
from rhpc_env.cyber.attacks import AttackState, ScriptedAttack, attack_from_scenario
from rhpc_env.cyber.detectors import DetectorState, detect
from rhpc_env.cyber.graph import CommGraph
from rhpc_env.cyber.targets import draw_compromised, targets
from rhpc_env.grid.dispatch import Dispatch, dispatch, increment_row, increments
from rhpc_env.grid.dynamics import DynamicModel, DynamicsState
from rhpc_env.grid.loads import BusLoads, LoadProfile
from rhpc_env.grid.physics import Dynamic, Physics, PhysicsState, make_physics, physics_inputs
from rhpc_env.grid.powerflow import FeederModel, GridResult, build_feeder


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
    bus_loads: BusLoads  # the forecast per bus and how the total fluctuation is spread
    max_delay: int  # tau_max in whole steps
    pcc_base: np.ndarray  # (2,) |P_pcc,sched|, |Q_pcc,sched| (MW, MVAr)
    pcc_usable: np.ndarray  # (2,) bool: grid-connected and |sched| >= min_base
    sigma: np.ndarray  # (3,) the configured attention sensitivities
    physics: Physics  # quasi-static or dynamic (grid/physics.py)

    n = property(lambda self: self.cfg.n_dg, doc="N, the number of DGs.")
    n_steps = property(lambda self: self.cfg.episode_steps, doc="T, the episode's steps.")
    load_share_p = property(lambda self: self.bus_loads.share_p,
                            doc="(n_bus,) each bus's share of the total P fluctuation.")
    load_share_q = property(lambda self: self.bus_loads.share_q, doc="Likewise for Q.")

    @property
    def dynamics(self) -> DynamicModel | None:
        """The dynamic model under ``physics: dynamic``, else None."""
        return self.physics.model if isinstance(self.physics, Dynamic) else None

    @cached_property
    def bases(self) -> tuple:
        """What the increments are standardised by: (P_DG, Q_DG, P_pcc,sched, Q_pcc,sched,
        pcc_usable, |PCC base|), as the kernels take it."""
        plan = self.dispatch
        return (self.p_base, self.q_base, float(plan.p_pcc_mw), float(plan.q_pcc_mvar),
                self.pcc_usable, self.pcc_base)

    @cached_property
    def limits(self) -> tuple:
        """What the setpoints of s(k+1) are clipped and lagged by, as the kernels take it:
        (P_DG, Q_DG, P limits, Q limits, is_gfm, alpha), alpha = dt / ``control.gfl_lag_s``
        (at most 1; -1: no lag, as under physics: dynamic, whose GFLs lag inside it)."""
        lag = self.cfg.control.gfl_lag_s
        alpha = min(1.0, self.cfg.dt_s / lag) if lag > 0 else -1.0
        return self.p_base, self.q_base, self.p_lim, self.q_lim, self.feeder.is_gfm, alpha


@dataclass
class SimState:
    """The batched state at step k (arrays lead with the batch axis B)."""

    k: np.ndarray  # (B,) int: each member's step (members reset one by one in a vector env)
    x: np.ndarray  # (B, N, 2) measured standardized increments x(k)
    s: np.ndarray  # (B, N, 2) commanded setpoint increments (the controller state)
    ref: np.ndarray  # (B, 2) SCADA reference Delta x^ref(k)
    act: np.ndarray  # (B, N, 2) activation flags a^ac_j(k)
    x_pcc: np.ndarray  # (B, 2) standardized PCC increment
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
    targets: np.ndarray  # (B, N, N) bool: where they act, compromised links of attacked members
    load_path: np.ndarray  # (B, T + 1, 2) total load fluctuation (MW, MVAr)
    delays: np.ndarray  # (B, T, N, N) int, tau_ij(k) in steps
    lost: np.ndarray  # (B, T, N, N) bool
    pcc_lost: np.ndarray  # (B, T) bool: the PCC measurement is lost at step k
    alive: np.ndarray  # (B,) bool: every network solve so far converged
    physics: PhysicsState = field(repr=False, default=None)  # type: ignore[assignment]
    grid: GridResult = field(repr=False, default=None)  # type: ignore[assignment]

    batch = property(lambda self: self.x.shape[0], doc="B, the number of members.")
    v = property(lambda self: self.physics.v,
                 doc="(B, n_bus) complex bus voltages of the last good network (the warm start).")

    @property
    def dyn(self) -> DynamicsState | None:
        """The dynamic model's state under ``physics: dynamic``, else None."""
        return self.physics if isinstance(self.physics, DynamicsState) else None

    @property
    def dyn_out(self) -> GridResult | None:
        """The network under ``physics: dynamic`` (its GFM fields set), else None."""
        return self.grid if self.grid.e is not None else None


@dataclass
class StepInfo:
    """What one step did, for rewards, metrics and ``info`` (arrays lead with B)."""

    grid: GridResult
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
    converged: np.ndarray  # (B,) this step's network solve converged

    @property
    def dyn_out(self) -> GridResult | None:
        """The network under ``physics: dynamic``, else None."""
        return self.grid if self.grid.e is not None else None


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
    pcc_base = np.abs([plan.p_pcc_mw, plan.q_pcc_mvar])
    return SimParams(
        cfg=cfg, feeder=feeder, graph=graph, dispatch=plan,
        protocol=protocol_params(cfg, graph.adj, p_base, q_base), predictor=pred,
        load=LoadProfile(cfg.load, cfg.dt_s), attack=attack_from_scenario(cfg),
        p_base=p_base, q_base=q_base,
        p_lim=np.array([dg.p_limits for dg in cfg.dgs]),
        q_lim=np.array([dg.q_limits for dg in cfg.dgs]),
        bus_loads=BusLoads.from_base(feeder.base_p_load_mw, feeder.base_q_load_mvar),
        max_delay=channel.max_delay_steps(cfg.comm.tau_max_s, cfg.dt_s),
        pcc_base=pcc_base, pcc_usable=(~np.array(cfg.islanded)) & (pcc_base >= cfg.min_base),
        sigma=np.asarray(cfg.control.attention.sigma, dtype=float),
        physics=make_physics(cfg, feeder),
    )


def reset(
    params: SimParams,
    rngs: Sequence[np.random.Generator],
    attacked: np.ndarray | None = None,
) -> SimState:
    """Start one episode per generator: draw its randomness, solve the first network.

    ``attacked`` (B,) bool marks the members on which injections act (default all); the
    attack-free twin of a member is the same generator's draws with ``attacked`` False.
    """
    cfg, n, t_steps, comm = params.cfg, params.n, params.n_steps, params.cfg.comm
    batch = len(rngs)
    paths, draws, comp = [], [], []
    for rng in rngs:
        paths.append(params.load.sample(t_steps, rng))
        draws.append(channel.draw(rng, t_steps, n, params.max_delay, comm.loss_prob,
                                  comm.pcc_loss_prob))
        comp.append(draw_compromised(cfg.fdi, params.graph, rng))
    delays, lost, pcc_lost = (np.stack(d) for d in zip(*draws, strict=True))
    compromised = np.stack(comp)
    attacked = np.ones(batch, dtype=bool) if attacked is None else np.asarray(attacked, bool)
    attack = params.attack.reset(batch, n, list(rngs)) if params.attack is not None else None
    p_set, q_set = np.tile(params.p_base, (batch, 1)), np.tile(params.q_base, (batch, 1))
    load_path = np.stack(paths)
    start = params.physics.reset(*params.bus_loads.at(load_path, np.zeros(batch, np.int64)),
                                 p_set, q_set)
    grid = start.grid
    x, x_pcc = increments(start.p_meas, start.q_meas, grid.p_pcc_mw, grid.q_pcc_mvar,
                          params.bases)
    s = np.zeros((batch, n, 2))
    act = activation(s, params.protocol)
    adj = params.graph.adj
    (sent, sent_act), (stamp, held, held_act) = channel.initial(x, act, adj, params.max_delay)
    return SimState(
        k=np.zeros(batch, dtype=np.int64), x=x, s=s, ref=np.zeros((batch, 2)), act=act,
        x_pcc=x_pcc, p_out=p_set, q_out=q_set, sent=sent, sent_act=sent_act, stamp=stamp,
        held=held, held_act=held_act,
        predictor=params.predictor.init_state((batch, n, n), held),
        attention=att.init_attention(x, adj, cfg.control.attention, fill=True),
        detectors=DetectorState.zeros(batch, n), attack=attack,
        compromised=compromised, attacked=attacked, targets=targets(compromised, attacked),
        load_path=load_path, delays=delays, lost=lost, pcc_lost=pcc_lost,
        alive=grid.converged.copy(), physics=start.state, grid=grid,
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
    changes = {name: splice(getattr(state, name), getattr(new, name), mask) for name in (
        "k", "x", "s", "ref", "act", "x_pcc", "p_out", "q_out", "stamp", "held", "held_act",
        "compromised", "attacked", "targets", "load_path", "delays", "lost", "pcc_lost",
        "alive",
    )}
    changes.update({name: splice(getattr(state, name), getattr(new, name), mask, axis=1)
                    for name in ("sent", "sent_act")})
    changes.update({name: splice_fields(getattr(state, name), getattr(new, name), mask)
                    for name in ("physics", "grid", "detectors")})
    if state.attack is not None:
        changes["attack"] = splice_fields(state.attack, new.attack, mask)
    changes["predictor"] = state.predictor.where(mask, spread_fields(new.predictor, mask))
    fresh_att = att.init_attention(state.x, params.graph.adj, params.cfg.control.attention,
                                   fill=True)
    fresh_att = replace(fresh_att, **{
        f: splice(getattr(fresh_att, f), getattr(new.attention, f), mask,
                  axis=1 if "hist" in f else 0)
        for f in ("recv_hist", "own_hist", "recv_ema", "own_ema", "scores")})
    changes["attention"] = att.reset_rows(state.attention, mask, fresh_att)
    return replace(state, **changes)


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
    cfg, adj, k = params.cfg, params.graph.adj, state.k
    injection, hold = channel.external(injection, hold, state.held.shape)
    predicted = params.predictor.predict(state.predictor)  # read-only, kept as such in StepInfo
    estimate = np.ascontiguousarray(predicted, dtype=float)
    ring, draws = (state.sent, state.sent_act), (state.delays, state.lost, state.pcc_lost)
    inbox = (state.stamp, state.held, state.held_act)
    usable = bool(params.pcc_usable[0])

    # 1-2. broadcast, delivery, false data; 3. the predictor fills lost packets (channel.py)
    attack_state = state.attack
    if params.attack is None:
        false_data = (state.targets, channel.NO_VALUES, injection, hold)
        ring, packets, a_pcc, phi, inbox, used, residual = channel.transmit(
            k, state.x, state.act, ring, draws, inbox, false_data, estimate, adj, usable)
    else:
        ring, packets, a_pcc = channel.deliver(k, state.x, state.act, ring, draws, state.stamp,
                                               adj, usable)
        attack_state, scripted = params.attack.inject(attack_state, k, k * cfg.dt_s, packets[0],
                                                      state.targets)
        false_data = (state.targets, np.ascontiguousarray(scripted, dtype=float), injection, hold)
        phi, inbox, used, residual = channel.receive(packets, inbox, false_data, estimate, adj)
    fresh = packets[2]
    pred_state = params.predictor.update(state.predictor, used, fresh)

    # 4. attention, detectors, protocol, the next reference and activation flags
    att_state, scores, a_weights = att.update_with_weights(
        state.attention, used, state.x, fresh, adj, cfg.control.attention,
        params.sigma if sigma is None else sigma,
    )
    det_state, alarms = detect(state.detectors, residual, fresh, a_weights, adj, cfg.detectors)
    s_next, weights, ref_next, act = protocols.advance(
        params.protocol, state.x, state.s, used, scores, inbox[2], state.ref, state.x_pcc, a_pcc)

    # 5. the DG setpoints, the physics over the step at the next step's load, x(k+1)
    p_out, q_out, p_load, q_load = physics_inputs(
        s_next, params.limits, state.p_out, state.q_out, state.load_path, k,
        params.bus_loads.packed)
    after = params.physics.step(state.physics, p_load, q_load, p_out, q_out)
    grid = after.grid
    k_next, ok, all_ok, x, s, ref, x_pcc = _accept(
        k, state.alive, grid.converged, (after.p_meas, after.q_meas, grid.p_pcc_mw,
                                         grid.q_pcc_mvar),
        params.bases, (state.x, state.s, state.ref, state.x_pcc), s_next, ref_next,
        params.physics.x_is_command)
    new_state = SimState(
        k=k_next, x=x, s=s, ref=ref, act=act, x_pcc=x_pcc, p_out=p_out, q_out=q_out,
        sent=ring[0], sent_act=ring[1], stamp=inbox[0], held=inbox[1], held_act=inbox[2],
        predictor=pred_state, attention=att_state, detectors=det_state, attack=attack_state,
        compromised=state.compromised, attacked=state.attacked, targets=state.targets,
        load_path=state.load_path, delays=state.delays, lost=state.lost, pcc_lost=state.pcc_lost,
        alive=ok,
        physics=after.state if all_ok else params.physics.keep(ok, after.state, state.physics),
        grid=grid,
    )
    info = StepInfo(
        grid=grid, fresh=fresh, delivered=packets[0], used=used, predicted=predicted, phi=phi,
        scores=scores, weights=weights, attention_weights=a_weights, alarms=alarms,
        residual=residual, converged=grid.converged,
    )
    return new_state, info


@numba.njit(cache=True)
def _accept(k, alive, converged, measured, bases, old, s_next, ref_next,
            x_is_command):  # pragma: no cover (compiled)
    """Step 5's bookkeeping: k + 1, and where the member's network converged (and every one
    before did, ``ok``) the measured x(k+1) and x_pcc, s(k+1) and ref(k+1); elsewhere the ``old``
    (x, s, ref, x_pcc). A DG flagged in ``x_is_command`` takes s(k+1) as its x(k+1). Also
    whether every member is ok."""
    b = k.shape[0]
    ok = np.empty(b, dtype=np.bool_)
    all_ok = True
    x, s, ref, x_pcc = old[0].copy(), old[1].copy(), old[2].copy(), old[3].copy()
    for bb in range(b):
        ok[bb] = converged[bb] and alive[bb]
        all_ok = all_ok and ok[bb]
        if ok[bb]:
            increment_row(measured, bb, bases, x, x_pcc)
            for i in range(x_is_command.shape[0]):
                if x_is_command[i]:
                    for m in range(2):
                        x[bb, i, m] = s_next[bb, i, m]
            s[bb] = s_next[bb]
            ref[bb] = ref_next[bb]
    return k + 1, ok, all_ok, x, s, ref, x_pcc


def rngs_from_seeds(seeds: Sequence[int]) -> list[np.random.Generator]:
    """One generator per seed (numpy's default PCG64)."""
    return [np.random.default_rng(seed) for seed in seeds]
