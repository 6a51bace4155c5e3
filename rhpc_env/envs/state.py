"""The env state: what changes from step to step (gymnax's ``EnvState``), and its resets.

Owns :class:`EnvState` (the sim batch's state, the last step's per-link arrays, the attacker's
slots and what it saw on them, the reward terms, each env's scripted attack) and
:func:`restart`, which starts new episodes in all or some envs from their generators.

Randomness. Env b draws only from its own generator (``rngs[b]``), in this order at each episode
start: the scripted-attack index (only when the non-learning attacker has more than one attack
to choose from), then everything ``sim.reset`` draws (load path, delays, losses, compromised
links, attack signs/phases). The twin's generator is a deep copy of env b's taken just before
``sim.reset`` draws from it, so env and twin see the same load path, delays, packet losses and
compromised links. Per-env restarts use ``sim.reset_members``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rhpc_env import sim
from rhpc_env.control.attention import attention_weights
from rhpc_env.envs.kernels import Links, Memory, Slots
from rhpc_env.envs.params import EnvParams
from rhpc_env.envs.spec import DEFENDER_TERMS
from rhpc_env.envs.suite import AttackSuite


@dataclass(frozen=True, eq=False)
class EnvState:
    """The state of B envs (arrays lead with B but ``sim``'s, which has the twins' rows)."""

    sim: sim.SimState
    last: sim.StepInfo | None  # the last step's, for analyses (None after a reset)
    kind: np.ndarray  # (B,) int: each env's scripted attack, an index into the suite
    slots: Slots  # (B, S) the attacker's slots
    n_valid: np.ndarray  # (B,) its valid slots (at least 1)
    memory: Memory  # (B, S, 2) what it saw on them
    links: Links  # the per-link arrays of the last step (or reset)
    terms: dict[str, np.ndarray]  # {reward term: (B,)} of the last step (0 after a reset)


def zero_terms(params: EnvParams) -> dict[str, np.ndarray]:
    """Every reward term of the envs, 0."""
    names = list(DEFENDER_TERMS)
    if params.attacker_learns:
        names = ["damage", "own_alarms", "energy"] + names
    return {k: np.zeros(params.num_envs) for k in names}


def draw_kinds(params: EnvParams, rngs: Sequence[np.random.Generator],
               forced: str | None) -> np.ndarray:
    """The scripted attack of each restarted env: drawn from its generator (when the suite has
    several), or ``forced`` (a name of the suite; the draw still happens)."""
    kinds = np.zeros(len(rngs), dtype=np.int64)
    suite = params.suite
    if suite is None:
        if forced is not None:
            raise ValueError("options['attack'] needs a scripted attacker (the attacker role is "
                             "learning, or attacks='none')")
        return kinds
    if suite.k > 1:
        kinds = np.array([int(r.integers(suite.k)) for r in rngs], dtype=np.int64)
    if forced is not None:
        if forced not in suite.names:
            raise ValueError(f"options['attack'] = {forced!r} is not one of the suite's attacks "
                             f"{list(suite.names)}")
        kinds[:] = suite.names.index(forced)
    return kinds


def _slots(params: EnvParams, state: sim.SimState) -> Slots:
    """The attacker's slots of the episode: the fixed links, or the first ``per_node``
    compromised incoming links of each receiver (senders in index order)."""
    b, n, s = params.num_envs, params.n_dg, params.n_slots
    if params.fixed_slots is not None:
        recv, send, valid = (np.broadcast_to(a, (b, s)) for a in params.fixed_slots)
        return Slots(recv, send, valid & state.compromised[:b][np.arange(b)[:, None], recv, send])
    per = params.cfg.fdi.per_node
    comp = state.compromised[:b]
    order = np.argsort(~comp, axis=2, kind="stable")[:, :, :per]  # (B, N, P)
    valid = np.take_along_axis(comp, order, axis=2).reshape(b, s)
    recv = np.broadcast_to(np.repeat(np.arange(n), per), (b, s))
    return Slots(recv, order.reshape(b, s), valid)


def _where_rows(mask: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    return np.where(mask.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)


def _fresh_links(params: EnvParams, state: sim.SimState) -> Links:
    """The per-link arrays at reset: no packet moved, the held values, uniform weights."""
    b, n = params.num_envs, params.n_dg
    no_alarm = np.zeros((b, n, n), dtype=bool)
    return Links(
        fresh=no_alarm, delivered=state.held[:b], used=state.held[:b],
        residual=np.zeros((b, n, n, 2)),
        weights=attention_weights(state.attention.scores[:b], params.adjacency),
        chi2=no_alarm, cusum=no_alarm, attention=no_alarm, any=no_alarm,
        phi=np.zeros((b, n, n, 2)))


def restart(params: EnvParams, state: EnvState | None, mask: np.ndarray,
            rngs: Sequence[np.random.Generator], options: Mapping[str, Any]) -> EnvState:
    """New episodes in the envs where ``mask`` (B,) is True (all of them without a ``state``),
    each from its generator ``rngs[b]``; ``options``: the checked ``reset(options=...)``."""
    b = params.num_envs
    idx = np.flatnonzero(mask)
    drawn = [rngs[i] for i in idx]
    kinds = draw_kinds(params, drawn, options.get("attack"))
    twins = [copy.deepcopy(r) for r in drawn] if params.twin else []
    full = state is None or bool(mask.all())
    if full:
        sim_state = sim.reset(params.sim, drawn + twins, attacked=params.attacked)
        kind = kinds
    else:
        mask_rows = np.concatenate([mask, mask]) if params.twin else mask
        sim_state = sim.reset_members(params.sim, state.sim, mask_rows, drawn + twins,
                                      attacked=params.attacked)
        kind = state.kind.copy()
        kind[idx] = kinds
    if params.suite is not None:
        kind_rows = np.concatenate([kind, kind]) if params.twin else kind
        sim_state = dataclasses.replace(
            sim_state, attack=AttackSuite.with_kinds(sim_state.attack, kind_rows))
    slots = _slots(params, sim_state)
    n, s = params.n_dg, params.n_slots
    held = sim_state.held[:b].reshape(-1, 2)[np.arange(b)[:, None] * n * n + slots.recv * n
                                             + slots.send]
    fresh = _fresh_links(params, sim_state)
    if full:
        memory = Memory(held, held.copy(), np.zeros((b, s, 2)))
        links, terms = fresh, zero_terms(params)
    else:
        m = mask[:, None, None]
        old = state.memory
        memory = Memory(np.where(m, held, old.sent), np.where(m, held, old.received),
                        np.where(m, 0.0, old.phi))
        links = Links(*(_where_rows(mask, new, prev)
                        for new, prev in zip(fresh, state.links, strict=True)))
        terms = {k: np.where(mask, 0.0, v) for k, v in state.terms.items()}
    return EnvState(sim=sim_state, last=None, kind=kind, slots=slots,
                    n_valid=np.maximum(slots.valid.sum(axis=1), 1), memory=memory, links=links,
                    terms=terms)


__all__ = ["EnvState", "draw_kinds", "restart", "zero_terms"]
