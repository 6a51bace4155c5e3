"""The batched RL core: B environments over one ``rhpc_env.sim`` batch, actions in, arrays out.

Every RL front end of the project (the PettingZoo ``ParallelEnv`` with B = 1, the Gymnasium
single-agent views with B = 1, the Gymnasium ``VectorEnv`` and the Stable-Baselines3 ``VecEnv``
with B = N) is a thin layer over :class:`RHPCCore`, so they share one definition of the spaces,
observations, rewards and episode ends. The specification of those (tables, reward formulas,
episode end, options) is the docstring of :class:`rhpc_env.envs.parallel.RHPCParallelEnv`.

Owns one step and the observations, as pure functions of the constant
:class:`~rhpc_env.envs.params.EnvParams` and the changing
:class:`~rhpc_env.envs.state.EnvState` (gymnax's split, as ``sim`` has ``SimParams`` and
``SimState``): :func:`step`, :func:`observe`, :func:`injection_active`; and
:class:`RHPCCore`, which holds one params, the current state and each env's generator for the
front ends. The layouts are :mod:`rhpc_env.envs.spec`, the options :mod:`rhpc_env.envs.options`,
resets :mod:`rhpc_env.envs.state`, the info :mod:`rhpc_env.envs.info`.

Randomness. Env b draws only from its own generator ``rngs[b]`` (seeded by ``reset(seed=...)``
of the front end; a vector env seeds member b with seed + b, as Gymnasium and SB3 do); the
order of the draws is in :mod:`rhpc_env.envs.state`. Nothing reads global numpy or torch state,
so one seed gives one trajectory, bit for bit alone or in a batch (every row's arithmetic is its
own) and on every machine (no BLAS or numpy SIMD transcendental on the path: see
:mod:`rhpc_env.control.predictor` and :mod:`rhpc_env.grid.powerflow`).

Performance. One step is one ``sim.step`` on the whole batch plus a compiled kernel each for
the attacker's injection, the defender's sigma, the rewards and each role's observation
(:mod:`rhpc_env.envs.kernels`, numpy's arithmetic bit for bit; no Python loop over the batch;
numpy's per-call overhead made those ~200 us of a B = 1 step).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from rhpc_env import sim
from rhpc_env.config import ScenarioConfig
from rhpc_env.envs import kernels
from rhpc_env.envs.info import build_info, flat_info, link_labels, render_row, row_info, slot_labels
from rhpc_env.envs.kernels import COMPILE_NOTICE, Links, Memory, announce_compilation
from rhpc_env.envs.options import (
    INFO_MODES,
    OPTION_FLOOR,
    OPTION_LIMIT,
    RESET_OPTIONS,
    EnvOptions,
    check_attacks,
    check_info_mode,
    check_links,
    reset_options,
    resolve_config,
)
from rhpc_env.envs.params import EnvParams, cached_params, make_env_params
from rhpc_env.envs.spec import (
    DEFENDER_TERMS,
    LINK_FIELDS,
    OBS_CLIP,
    PHI_CAP,
    ROLES,
    TERM_CLIP,
    TERM_NAMES,
    Field,
    Group,
    Layout,
    action_to_sigma,
    sigma_to_action,
    spec_table,
)
from rhpc_env.envs.state import EnvState, restart


def flat_action(action: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``action`` as the flat float64 array the step's kernels take (they clean it: NaN -> 0,
    +-inf and out-of-range values clipped to [-1, 1]), once it is checked: anything but numbers
    is a TypeError, numbers of another shape than ``shape`` a ValueError, each naming ``what``
    (e.g. "the attacker action (its action space (10,))") and what was given. These are
    programming errors, not physics; the step raises them before anything is stepped."""
    try:
        a = action if isinstance(action, np.ndarray) else np.asarray(action)
    except ValueError:  # a ragged nest of lists
        a = np.empty((), dtype=object)
    if a.dtype.kind not in "biuf":
        raise TypeError(f"{what} must be numbers of shape {shape}, got "
                        f"{type(action).__name__} {action!r:.80}")
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float64).reshape(-1)


def injection_active(params: EnvParams, state: EnvState) -> np.ndarray:
    """(B,) bool: injections act at the next step (its k >= the first attack step)."""
    return state.sim.k[: params.num_envs] >= params.first_attack_step


def _plant(st: sim.SimState) -> tuple:
    """The kernels' :class:`~rhpc_env.envs.kernels.Plant` of a sim state, as a plain tuple."""
    return st.x, st.act, st.ref, st.grid.freq_dev_hz, st.alive


def _attack_on(params: EnvParams, kind: np.ndarray, active: np.ndarray) -> np.ndarray:
    """(B,) the attack acts this step: the learner's from the first attack step, a scripted
    one where the env drew an attack (not "none")."""
    if params.attacker_learns:
        return active
    if params.suite is None:
        return np.zeros(params.num_envs, dtype=bool)
    return active & params.suite.is_attack[kind]


def _rewards(params: EnvParams, st: sim.SimState, links: Links, memory: Memory,
             n_valid: np.ndarray, attack_on: np.ndarray,
             ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(terms, rewards) of the step just taken (see the spec).

    One kernel (:func:`rhpc_env.envs.kernels.rewards`): band and tracking are the one-step
    versions of :func:`rhpc_env.metrics.spread` (mean over P and Q; 0 with no active DG) and
    :func:`rhpc_env.metrics.reference_tracking_error` over the active DGs (a test checks
    they agree); every non-negative term is clipped to [0, TERM_CLIP] (NaN -> TERM_CLIP), and
    a failed power flow gives every physical term TERM_CLIP.
    """
    learns = params.attacker_learns
    terms, rewards = kernels.rewards(
        _plant(st), st.compromised[: params.num_envs], links.any, attack_on, learns, memory.phi,
        n_valid, tuple(params.costs))
    out_terms = dict(zip(DEFENDER_TERMS, terms[:4], strict=True))
    out = {"defender": rewards[0]}
    if learns:
        out_terms.update(damage=terms[4], own_alarms=terms[5], energy=terms[6])
        out["attacker"] = rewards[1]
    return out_terms, out


def step(params: EnvParams, state: EnvState, attacker_action: Any = None,
         defender_action: Any = None,
         ) -> tuple[EnvState, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Every env one step on: (state, rewards {role: (B,)}, terminated, truncated).

    Actions: numbers of shape ``params.action_shapes[role]`` for the learning roles, else a
    TypeError or ValueError before anything is stepped (:func:`flat_action`); ignored for the
    others. NaN -> 0; +-inf and out-of-range values are clipped to [-1, 1].
    """
    b, opt, shapes, what = params.num_envs, params.options, params.action_shapes, \
        params.action_what
    # both actions are checked before either kernel runs
    a_att = flat_action(attacker_action, shapes["attacker"], what["attacker"]) \
        if params.attacker_learns else None
    a_def = flat_action(defender_action, shapes["defender"], what["defender"]) \
        if params.defender_learns else None
    active = injection_active(params, state)
    slots = tuple(state.slots)
    phi, injection, hold = state.memory.phi, None, None
    if params.attacker_learns:
        phi, injection, hold = kernels.attacker_injection(
            a_att, active, slots, phi, params.form, float(opt.phi_max), params.rows, params.n_dg)
    sigma = None
    if params.defender_learns:
        sigma = kernels.defender_sigma(a_def, params.sigma_ref_flat, float(opt.sigma_max),
                                       params.rows)
        if opt.sigma_per_node:
            sigma = sigma.reshape(params.rows, params.n_dg, 3)
    st, info = sim.step(params.sim, state.sim, injection=injection, sigma=sigma,
                        hold=hold if params.form == 2 else None)
    al = info.alarms
    links = Links(
        fresh=info.fresh[:b], delivered=info.delivered[:b], used=info.used[:b],
        residual=info.residual[:b], weights=info.attention_weights[:b], chi2=al["chi2"][:b],
        cusum=al["cusum"][:b], attention=al["attention"][:b], any=al["any"][:b],
        phi=info.phi[:b])
    memory = Memory(state.memory.sent, state.memory.received, phi)
    if params.attacker_learns:
        sent, received = kernels.update_seen(tuple(links), slots, memory.sent, memory.received)
        if params.form == 2:  # phi: the false data on the slot's last delivered packet
            phi = np.where(state.slots.valid[:, :, None], received - sent, 0.0)
        memory = Memory(sent, received, phi)
    terms, rewards = _rewards(params, st, links, memory, state.n_valid,
                              _attack_on(params, state.kind, active))
    new = EnvState(sim=st, last=info, kind=state.kind, slots=state.slots,
                   n_valid=state.n_valid, memory=memory, links=links, terms=terms)
    return new, rewards, ~st.alive[:b], st.k[:b] >= params.horizon


def observe(params: EnvParams, state: EnvState, role: str) -> np.ndarray:
    """(B, dim) float32 observation of ``role`` for every env (a new array): the features of
    the spec, clipped to the observation space's bounds, NaN -> 0 (one kernel each,
    :mod:`rhpc_env.envs.kernels`)."""
    b, st, opt = params.num_envs, state.sim, params.options
    low, high = params.bounds[role]
    clock = (st.k[:b], 1.0 / params.horizon, injection_active(params, state))  # a Clock
    g, links = st.detectors.g[:b], tuple(state.links)
    if role == "attacker":
        return kernels.observe_attacker(
            tuple(state.memory), 1.0 / opt.phi_max, tuple(state.slots), links, g,
            params.inv_std, clock, _plant(st), params.layouts["attacker"].groups[1].start,
            opt.knowledge == "full", low, high)
    return kernels.observe_defender(
        _plant(st), 1.0 / opt.freq_scale_hz, params.adjacency, params.link_recv,
        params.link_send, links, g, params.inv_std, clock, low, high)


class RHPCCore:
    """B microgrid environments (plus their attack-free twins) over one sim batch.

    ``learners``: the roles whose actions come from outside (a subset of ``ROLES``); the others
    are played by their reference: the attacker by the scripted attacks of ``options.attacks``
    (one drawn per episode from the env's generator; ``"none"``: no attack), the defender by the
    scenario's fixed sigma. See :class:`rhpc_env.envs.parallel.RHPCParallelEnv` for the spec.

    ``attack_window``: a learning attacker must have a step to act (``fdi.start_s`` before the
    episode's last step, else a ConfigError); False skips the check (evaluation with no attack).

    ``batched_actions``: :meth:`step` takes each learner's actions as (B, dim) (the vector
    front ends), or, False, as (dim,) (the B = 1 front ends, whose action space that is); any
    other shape is a ValueError (``action_shapes``).

    ``env_params`` (constant) and ``env_state`` (replaced at every reset and step) are the
    whole of it; the other attributes read them (``params`` and ``state`` are the simulator's).
    """

    def __init__(
        self,
        config: str | Path | ScenarioConfig,
        num_envs: int,
        learners: Sequence[str] = ROLES,
        options: EnvOptions | None = None,
        attack_window: bool = True,
        batched_actions: bool = True,
    ) -> None:
        announce_compilation()
        self.env_params = make_env_params(config, num_envs, learners, options, attack_window,
                                          batched_actions)
        self.env_state: EnvState | None = None
        self.rngs: list[np.random.Generator | None] = [None] * self.env_params.num_envs

    # ----------------------------------------------------------------------------------------
    # what the front ends, policies and analyses read (the params', read-only)

    options = property(lambda self: self.env_params.options, doc="The env options.")
    cfg = property(lambda self: self.env_params.cfg, doc="The resolved scenario.")
    params = property(lambda self: self.env_params.sim, doc="The simulator's ``SimParams``.")
    learners = property(lambda self: self.env_params.learners, doc="The learning roles.")
    attacker_learns = property(lambda self: self.env_params.attacker_learns)
    defender_learns = property(lambda self: self.env_params.defender_learns)
    B = property(lambda self: self.env_params.num_envs, doc="The number of envs.")
    R = property(lambda self: self.env_params.rows, doc="Rows of the sim batch (2 B: twins).")
    N = property(lambda self: self.env_params.n_dg, doc="The number of DGs.")
    S = property(lambda self: self.env_params.n_slots, doc="The attacker's slots.")
    E = property(lambda self: self.env_params.n_links, doc="The defender's links.")
    T = property(lambda self: self.env_params.horizon, doc="The episode's steps.")
    dt = property(lambda self: self.env_params.dt, doc="The step, s.")
    start_s = property(lambda self: self.env_params.start_s, doc="``fdi.start_s``.")
    first_attack_step = property(lambda self: self.env_params.first_attack_step,
                                 doc="The first step k whose injection acts.")
    twin = property(lambda self: self.env_params.twin, doc="The twins are in the batch.")
    suite = property(lambda self: self.env_params.suite, doc="The scripted attacks, or None.")
    attack_names = property(lambda self: self.env_params.attack_names)
    adj = property(lambda self: self.env_params.adjacency, doc="(N, N) adjacency.")
    names = property(lambda self: self.env_params.names, doc="The DGs' names.")
    link_recv = property(lambda self: self.env_params.link_recv)
    link_send = property(lambda self: self.env_params.link_send)
    sigma_ref = property(lambda self: self.env_params.sigma_ref, doc="The scenario's sigma.")
    observation_spaces = property(lambda self: self.env_params.observation_spaces)
    action_spaces = property(lambda self: self.env_params.action_spaces)
    action_shapes = property(lambda self: self.env_params.action_shapes)
    layouts = property(lambda self: self.env_params.layouts, doc="{role: Layout}.")

    # what the current state holds (the state's, read-only)

    @property
    def state(self) -> sim.SimState | None:
        """The sim batch's state (None before the first reset)."""
        return None if self.env_state is None else self.env_state.sim

    @property
    def last_info(self) -> sim.StepInfo | None:
        """The last step's ``sim.StepInfo``, for analyses (None after a reset)."""
        return None if self.env_state is None else self.env_state.last

    @property
    def terms(self) -> dict[str, np.ndarray]:
        """{reward term: (B,)} of the last step."""
        return self.env_state.terms

    slot_recv = property(lambda self: self.env_state.slots.recv, doc="(B, S) slot receivers.")
    slot_send = property(lambda self: self.env_state.slots.send, doc="(B, S) slot senders.")
    slot_valid = property(lambda self: self.env_state.slots.valid, doc="(B, S) valid slots.")

    def obs_indices(self, role: str) -> dict[str, np.ndarray]:
        """{feature name: indices into ``role``'s observation}: (count, width) for per-item
        features (width-1 features (count,)), (width,) or a scalar for global ones. E.g.
        ``obs[..., core.obs_indices("attacker")["phi"]]`` is (..., S, 2)."""
        return dict(self.env_params.layouts[role].index)

    # ----------------------------------------------------------------------------------------
    # seeding, resets and steps

    def seed(self, seeds: Sequence[int | None]) -> None:
        """Seed env b's generator with seeds[b] (None: keep it, or draw one from OS entropy)."""
        if len(seeds) != self.B:
            raise ValueError(f"need {self.B} seeds, got {len(seeds)}")
        for b, s in enumerate(seeds):
            if s is not None or self.rngs[b] is None:
                self.rngs[b] = seeding.np_random(None if s is None else int(s))[0]

    def reset(self, options: dict[str, Any] | None = None) -> None:
        """Start a new episode in every env (from the current generators; seed first)."""
        self._restart(np.ones(self.B, dtype=bool), options)

    def reset_rows(self, mask: np.ndarray, options: dict[str, Any] | None = None) -> None:
        """Start a new episode in the envs where ``mask`` (B,) is True; the others continue."""
        mask = np.asarray(mask, dtype=bool)
        if self.env_state is None:  # nothing to keep yet: start every env
            mask = np.ones(self.B, dtype=bool)
        if mask.any():
            self._restart(mask, options)

    def _restart(self, mask: np.ndarray, options: dict[str, Any] | None) -> None:
        checked = reset_options(options, RESET_OPTIONS)
        if any(self.rngs[i] is None for i in np.flatnonzero(mask)):
            self.seed([None] * self.B)
        self.env_state = restart(self.env_params, self.env_state, mask, self.rngs, checked)

    def injection_active(self) -> np.ndarray:
        """(B,) bool: injections act at the next step (its t = k dt >= fdi.start_s)."""
        return injection_active(self.env_params, self.env_state)

    def step(
        self, attacker_action: Any = None, defender_action: Any = None
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Advance every env one step. Returns (rewards {role: (B,)}, terminated, truncated)
        (see :func:`step`; (B, dim) actions, or (dim,) without ``batched_actions``)."""
        if self.env_state is None:
            raise RuntimeError("call reset() before step()")
        self.env_state, rewards, terminated, truncated = step(
            self.env_params, self.env_state, attacker_action, defender_action)
        return rewards, terminated, truncated

    # ----------------------------------------------------------------------------------------
    # observations and info

    def observe(self, role: str) -> np.ndarray:
        """(B, dim) float32 observation of ``role`` for every env (:func:`observe`)."""
        return observe(self.env_params, self.env_state, role)

    def info(self, row: int | None = None, mode: str = "full") -> dict[str, Any]:
        """The batch info, or env ``row``'s, in ``mode`` (:data:`INFO_MODES`; see
        :mod:`rhpc_env.envs.info`)."""
        return build_info(self.env_params, self.env_state, row, mode)

    def flat_info(self, row: int | None = None) -> dict[str, Any]:
        """The info one level deep (:func:`rhpc_env.envs.info.flat_info`)."""
        return flat_info(self.env_params, self.env_state, row)

    def render_row(self, row: int = 0) -> dict[str, Any]:
        """What the renderer records for env ``row`` at the current step."""
        return render_row(self.env_params, self.env_state, row)

    def link_labels(self) -> list[str]:
        """'DGj->DGi' for every defender link l."""
        return link_labels(self.env_params)

    def slot_labels(self, row: int = 0) -> list[str]:
        """'DGj->DGi' for every attacker slot of env ``row`` ('-' for an invalid slot)."""
        return slot_labels(self.env_params, self.env_state, row)


__all__ = [
    "COMPILE_NOTICE",
    "INFO_MODES",
    "LINK_FIELDS",
    "OBS_CLIP",
    "OPTION_FLOOR",
    "OPTION_LIMIT",
    "PHI_CAP",
    "RESET_OPTIONS",
    "ROLES",
    "TERM_CLIP",
    "TERM_NAMES",
    "EnvOptions",
    "EnvParams",
    "EnvState",
    "Field",
    "Group",
    "Layout",
    "RHPCCore",
    "action_to_sigma",
    "announce_compilation",
    "cached_params",
    "check_attacks",
    "check_info_mode",
    "check_links",
    "flat_action",
    "injection_active",
    "observe",
    "reset_options",
    "resolve_config",
    "row_info",
    "sigma_to_action",
    "spec_table",
    "step",
]
