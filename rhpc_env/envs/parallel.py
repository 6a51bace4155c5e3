"""PettingZoo ``ParallelEnv`` of the microgrid's attacker and defender (B = 1 of the core).

Owns the two-agent front end and, in :class:`RHPCParallelEnv`'s docstring, the spec of every
env of the package (spaces, rewards, start, end, info, arguments, versions).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from rhpc_env.config import ScenarioConfig
from rhpc_env.envs.core import RHPCCore
from rhpc_env.envs.options import EnvOptions, check_info_mode
from rhpc_env.envs.spec import ROLES


class RHPCParallelEnv(ParallelEnv):
    """Attacker and defender of a hybrid GFL/GFM microgrid's distributed secondary control.

    ## Description

    The IEEE 33-bus feeder (pandapower ``case33bw``) with five DGs (two grid-forming, three
    grid-following) runs the paper's RHPC secondary control: every 10 ms step each DG broadcasts
    its standardized increment x_i = (P_i - P_DG,i) / |P_DG,i| (and the same for Q) over a
    communication graph with delays, packet losses and a packet-loss predictor; each receiver
    weighs its neighbours by a multi-scale attention softmax, the GFMs track the SCADA
    reference, the GFLs project onto their limits, and an AC power flow gives the next x. Three
    detectors (chi-square, CUSUM, attention weight) watch every link. The **attacker** injects
    false data on its compromised links (at most ``fdi.f`` incoming links per node); the
    **defender** tunes the attention sensitivities sigma_1..3 (instantaneous, moving-average
    and exponential-average scales). The physics, protocol and cyber layer are
    :mod:`rhpc_env.sim`; this class is the batched core :class:`rhpc_env.envs.core.RHPCCore`
    with B = 1. Defaults below are for the packaged scenarios: N = 5 DGs, E = 18 directed links,
    S = 5 attacker slots (``fdi.per_node`` = 1 drawn link per receiver).

    ## Agents

    ``possible_agents = ["attacker", "defender"]``; the ``agents`` argument drops either. A
    dropped role is played by its reference policy: the attacker by the scripted attacks of
    ``attacks`` (default: the scenario's ``fdi.attack``, else no attack), the defender by the
    scenario's fixed sigma (``control.attention.sigma``, the paper's defender). Both act every
    step (simultaneous moves).

    ## Action spaces (Box, float32, [-1, 1]; fixed at construction)

    Every action's values are sanitised, never rejected: NaN -> 0, +-inf and values outside
    [-1, 1] clipped to [-1, 1]. Its form is checked, before anything is stepped: an action of
    another shape than its space's (nothing is reshaped: (10, 1) or (2, 5) for a (10,) space)
    is a ``ValueError``, one that is not numbers (a string, a dict) a ``TypeError``, and so is
    an action for an agent that is not one of ``agents`` a ``ValueError``, each naming the agent,
    the shape it needs and what it got.

    **attacker**, shape (2 S,): a[2 s + m] is the injection on slot s, dimension m (0 = P,
    1 = Q), in x units (a fraction of the sender's base power):

    | ``injection_form`` | what the receiver gets on slot s at a delivered packet k           |
    |--------------------|---------------------------------------------------------------------|
    | "direct" (default) | x_j(k - tau) + phi_s,m(k), phi_s,m(k) = phi_max a_s,m(k)            |
    | "rate"             | x_j(k - tau) + phi_s,m(k), phi_s,m(k) = phi_s,m(k-1) + phi_max      |
    |                    | a_s,m(k) (clipped at +-1e15): unbounded (ramp, exponential) growth  |
    | "hold"             | its last received value + phi_max a_s,m(k): the attacker writes the |
    |                    | packet, a = 0 holds (freezes) what the receiver sees, and the false |
    |                    | data phi is that value minus x_j(k - tau)                           |

    Slot s = p + per_node i is the p-th compromised incoming link of receiver DG i (senders in
    index order) when the links are drawn at reset (``fdi.links`` null: ``fdi.per_node`` per
    receiver), or the s-th entry of the fixed list ``fdi.links`` / ``compromised_links``. A
    slot that is not a compromised link (receiver with fewer neighbours than per_node, a fixed
    link that is not in the graph, a duplicate) is flagged ``valid`` = 0 and its action is
    unused. Injections act only from ``fdi.start_s`` (2 s) on: before, the action is ignored
    (phi = 0; in rate form phi stays 0 and starts accumulating at fdi.start_s; in hold form the
    first held value is the last true one received). The injection reaches the receiver only
    with a delivered packet (a lost packet carries nothing).

    **defender**, shape (3,) or (3 N,) with ``sigma_per_node`` (a[3 i + s] is DG i's sigma_s):
    sigma_s = sigma_ref,s (1 + a_s) for a_s <= 0 and sigma_ref,s + a_s (sigma_max - sigma_ref,s)
    for a_s > 0, a continuous piecewise-linear map of [-1, 1] onto [0, sigma_max] with a = 0
    giving the scenario's sigma_ref exactly (the reference defender's action is all zeros;
    :func:`rhpc_env.envs.spec.sigma_to_action` inverts the map).

    ## Observation spaces (Box, float32, bounds per feature; fixed at construction)

    Every feature is clipped to its range (values to +-1e6) and NaN is replaced by 0, so an
    observation is always finite and inside its space, whatever the injection (1e12 or more).
    "This step" is the step that produced the observation; at reset no packet has moved
    (fresh = 0, statistics 0, uniform attention weights). Observations are item-major: the
    features of slot / link / node 0, then of item 1, ... (P at the even, Q at the odd index of
    a pair). ``env.core.obs_indices(agent)[name]`` gives the indices of a feature, e.g. (S, 2)
    for the attacker's ``phi``; ``rhpc_env.envs.spec.spec_table(env.core, agent)`` prints the
    layout of a constructed env. The tables are generated from the layouts' data
    (:func:`rhpc_env.envs.spec.markdown_table`; a test keeps them equal); a..b in an index is
    the indices a to b. r is the residual received - predicted of the receiver's
    predictor, std = ``detectors.residual_std``.

    **attacker**: 14 S + 2 values (72 by default); with knowledge = "full" 14 S + 4 N + 4 (94).

    | index                 | name            | range    | meaning                                 |
    |-----------------------|-----------------|----------|-----------------------------------------|
    | 14 s + 0..1           | sent            | +-1e6    | true value x_j(k - tau) of the last     |
    |                       |                 |          | packet delivered on slot s (P, Q),      |
    |                       |                 |          | before phi                              |
    | 14 s + 2..3           | received        | +-1e6    | what the receiver got on slot s (sent + |
    |                       |                 |          | phi)                                    |
    | 14 s + 4..5           | phi             | +-1e6    | current injection phi / phi_max (P, Q); |
    |                       |                 |          | in hold form received - sent, over      |
    |                       |                 |          | phi_max                                 |
    | 14 s + 6              | fresh           | {0, 1}   | a packet arrived on the link this step  |
    | 14 s + 7              | chi2            | [0, 1e6] | chi-square statistic sum_m (r_m /       |
    |                       |                 |          | std_m)^2 of the link                    |
    | 14 s + 8              | cusum           | [0, 1e6] | CUSUM statistic g of the link           |
    | 14 s + 9              | weight          | [0, 1]   | attention weight a_ij of the link       |
    | 14 s + 10             | alarm_chi2      | {0, 1}   | chi-square alarm on the link this step  |
    | 14 s + 11             | alarm_cusum     | {0, 1}   | CUSUM alarm on the link this step       |
    | 14 s + 12             | alarm_attention | {0, 1}   | attention-weight alarm on the link this |
    |                       |                 |          | step                                    |
    | 14 s + 13             | valid           | {0, 1}   | slot s is a compromised link            |
    | 14 S + 0              | time            | [0, 1]   | k / T                                   |
    | 14 S + 1              | active          | {0, 1}   | injections act at the next step (k dt   |
    |                       |                 |          | >= fdi.start_s)                         |
    | 14 S + 2 + 4 i + 0..1 | x               | +-1e6    | (full) DG i's standardized increment    |
    |                       |                 |          | x_i (P, Q)                              |
    | 14 S + 2 + 4 i + 2..3 | activation      | {0, 1}   | (full) DG i's activation flags a^ac_i   |
    |                       |                 |          | (P, Q)                                  |
    | 14 S + 4 N + 2 + 0..1 | ref             | +-1e6    | (full) SCADA reference Delta x^ref      |
    |                       |                 |          | (P, Q)                                  |

    **defender**: 6 N + 7 E + 5 values (161 by default); link l is the l-th True entry of the
    adjacency adj[i, j] (receiver i, sender j) in row-major order (``core.link_labels()``):

    | index             | name            | range    | meaning                                     |
    |-------------------|-----------------|----------|---------------------------------------------|
    | 6 i + 0..1        | x               | +-1e6    | DG i's standardized increment x_i (P, Q)    |
    | 6 i + 2..3        | spread          | [0, 1e6] | max - min over x_i and the values DG i used |
    |                   |                 |          | for its neighbours this step (P, Q)         |
    | 6 i + 4..5        | activation      | {0, 1}   | a^ac_i (P, Q); 0 = the GFL is saturated     |
    | 6 N + 0..1        | ref             | +-1e6    | SCADA reference Delta x^ref (P, Q)          |
    | 6 N + 2           | freq            | +-1e6    | frequency deviation / freq_scale_hz         |
    | 6 N + 3 + 7 l + 0 | fresh           | {0, 1}   | a packet arrived on the link this step      |
    | 6 N + 3 + 7 l + 1 | chi2            | [0, 1e6] | chi-square statistic sum_m (r_m / std_m)^2  |
    |                   |                 |          | of the link                                 |
    | 6 N + 3 + 7 l + 2 | cusum           | [0, 1e6] | CUSUM statistic g of the link               |
    | 6 N + 3 + 7 l + 3 | weight          | [0, 1]   | attention weight a_ij of the link           |
    | 6 N + 3 + 7 l + 4 | alarm_chi2      | {0, 1}   | chi-square alarm on the link this step      |
    | 6 N + 3 + 7 l + 5 | alarm_cusum     | {0, 1}   | CUSUM alarm on the link this step           |
    | 6 N + 3 + 7 l + 6 | alarm_attention | {0, 1}   | attention-weight alarm on the link this     |
    |                   |                 |          | step                                        |
    | 6 N + 7 E + 3 + 0 | time            | [0, 1]   | k / T                                       |
    | 6 N + 7 E + 3 + 1 | active          | {0, 1}   | injections act at the next step (k dt >=    |
    |                   |                 |          | fdi.start_s)                                |

    ## Rewards (per step, float, always finite)

    Every non-negative term is clipped to [0, 10] (``TERM_CLIP``; NaN -> 10), and the physical
    terms (damage, band, tracking, freq) are 10 on a step whose power flow failed (a collapse is
    the worst outcome for the defender and the most damage for the attacker). With x, ref, the
    activation flags and the alarms after the step:

    * attacker = damage - lambda_alarm * own_alarms - energy_cost * energy, where damage =
      mean over DGs i and m in {P, Q} of |x_i,m - x_twin_i,m|, x_twin being the attack-free
      twin (same seed, same random draws, same defender actions, no injection; it runs as an
      extra row of the same sim batch), so damage is the attack's own effect; own_alarms = the
      number of compromised links with any alarm this step while injections act (t >=
      fdi.start_s); energy = mean over valid slots of sum_m (phi_s,m / phi_max)^2 (in hold
      form phi is the false data on the slot's last delivered packet, received - sent).
    * defender = -(band + tracking + freq) - false_alarm_cost * false_alarms, where band =
      the mean over P and Q of (max - min of x over the active DGs, i.e. activation = 1; 0 when
      none is, as :func:`rhpc_env.metrics.spread` for one step), tracking = mean over the
      active DGs and P, Q of |x - ref| (:func:`rhpc_env.metrics.reference_tracking_error`),
      freq = |Delta f| / freq_scale_hz, and false_alarms = the number of links with an alarm
      that are not under attack this step (every link before fdi.start_s, or when the scripted
      attacker drew "none").

    The terms are in ``info["reward_terms"]``.

    ## Starting state

    Each episode starts balanced at x = 0 (the tertiary dispatch at the forecast load), with
    its randomness drawn from the env's generator ``np_random`` (seeded by ``reset(seed=...)``):
    the scripted attack (when the attacker is not learning and has several), then the load
    path, delays, packet losses, PCC losses and the compromised links (when drawn).

    ## Episode end

    * termination: a power flow fails to converge (``info["powerflow_converged"]`` False;
      the state is frozen at the last converged step). Nothing raises inside ``step``.
    * truncation: after ``episode_steps`` steps (the scenario's, 1000 = 10 s, or the argument;
      ``max_cycles`` is PettingZoo's name for it and sets it; ``env.core.T`` reads it). The
      Gymnasium views and vector envs truncate there too (the one time limit; their ids
      register no ``max_episode_steps``, :mod:`rhpc_env.envs.registration`).
    Both agents end together; ``agents`` is then empty and ``step`` raises until ``reset``.

    ## Info (every agent, the same content; the nested dicts are shared between the agents)

    ``grid``: numpy arrays ``vm_pu``, ``va_degree`` (per bus), ``p_dg_mw``, ``q_dg_mvar``,
    ``dg_bus`` (per DG), ``p_load_mw``, ``q_load_mvar`` (per bus), and floats ``p_pcc_mw``,
    ``q_pcc_mvar``, ``freq_dev_hz``, bool ``converged``; ``x`` (N, 2) standardized increments;
    ``saturated`` (N, 2) bool (activation = 0); ``alarms`` (N, N) bool, any detector, [receiver,
    sender]; ``powerflow_converged`` bool; ``reward_terms`` (dict of floats); ``k`` (step);
    ``compromised`` (N, N) bool; ``phi`` (N, N, 2) the injection applied this step (scripted or
    learned); ``attack`` (name of the scripted attack, when one is drawn).

    ``info="flat"`` gives the same values one level deep, only numpy arrays and numpy scalars
    (``np.float64``, ``np.int64``, ``np.bool_``): what TorchRL's ``PettingZooWrapper`` and
    ``GymEnv``, skrl and Tianshou turn into tensors without a wrapper. The nested entries become
    ``"grid.vm_pu"``, ..., ``"grid.converged"``, ``"reward_terms.damage"``, ... (in the order
    damage, own_alarms, energy, band, tracking, freq, false_alarms, those that exist), and
    ``attack`` becomes ``"attack_id"`` (the index of the scripted attack in
    ``env.core.suite.names``). Its keys are fixed at construction: the same at reset and at
    every step. ``info="minimal"`` gives ``{}`` (the cheapest: nothing is gathered).

    ## Arguments

    ``config``: a packaged scenario name ("islanded", "grid_connected"), a YAML path or a
    :class:`rhpc_env.config.ScenarioConfig`. ``agents``: the learning roles (default both).
    ``render_mode``: None, "rgb_array" or "human" (a matplotlib figure of the episode so far:
    increments, DG outputs, attention weights, alarms; ``metadata["render_fps"]`` 10, which a
    frame of a full episode keeps: the figure and its artists are made once and updated).
    ``info``: "full" (default, the nested dict above), "flat" or "minimal" (see Info).
    ``max_cycles``: PettingZoo's name for ``episode_steps`` (``pettingzoo.test.max_cycles_test``
    and ``pettingzoo.make(..., max_cycles=...)`` pass it); giving both with different values is
    a ValueError. A learning attacker needs a step that its injections act on: ``max_cycles``
    (or ``episode_steps``) must exceed ``fdi.start_s`` / dt (200 steps in the packaged scenarios),
    else the constructor raises :class:`rhpc_env.errors.ConfigError`. Keyword options
    (:class:`rhpc_env.envs.options.EnvOptions`), each checked at construction: a value of another
    type is a ``TypeError``, one out of its range a ``ValueError`` (``ConfigError`` for the
    scenario-dependent ones), naming the option and what it allows. "int" means an ``int`` or a
    numpy integer (a bool or a float is refused, even 300.0), "float" any real number but a
    bool, finite and inside its range, "bool" only ``True`` / ``False`` (or ``numpy.bool_``):

    | option            | type, range                 | default  | meaning                      |
    |-------------------|-----------------------------|----------|------------------------------|
    | predictor         | None, "hold" or "lstm"      | None     | packet-loss predictor (None: |
    |                   |                             |          | the config's)                |
    | attacks           | None, "suite", "none", a    | None     | scripted attacks of a non-   |
    |                   | packaged attack name        |          | learning attacker, one drawn |
    |                   | (``list_attacks()``), a     |          | per episode ("suite": all of |
    |                   | YAML path, or a non-empty   |          | configs/attacks; None: the   |
    |                   | list of names / paths       |          | config's fdi.attack or none) |
    | compromised_links | "config", None, or a list   | "config" | fixed compromised links;     |
    |                   | of (sender, receiver) pairs |          | None: drawn at reset         |
    |                   | of two DG names of the      |          | (per_node per receiver);     |
    |                   | scenario                    |          | "config": fdi.links          |
    | per_node          | None or int in [0, fdi.f]   | None     | drawn links per receiver     |
    |                   |                             |          | (None: fdi.per_node)         |
    | episode_steps     | None or int in [1, 1e6]     | None     | episode length T, the one    |
    |                   |                             |          | time limit (None: config's)  |
    | phi_max           | float in [1e-6, 1e15]       | 1.0      | injection scale (x units;    |
    |                   |                             |          | 1e15 caps the injection)     |
    | injection_form    | "direct", "rate" or "hold"  | "direct" | attacker action form (see    |
    |                   |                             |          | Action spaces)               |
    | knowledge         | "links" or "full"           | "links"  | attacker sees its links only |
    |                   |                             |          | or also x, activation, ref   |
    | sigma_max         | float in [1e-6, 1e6],       | 10.0     | upper end of the defender's  |
    |                   | >= the config's sigma       |          | sigma range                  |
    | sigma_per_node    | bool                        | False    | one sigma triple per DG      |
    | lambda_alarm      | float in [0, 1e6]           | 0.1      | attacker penalty per alarm   |
    | energy_cost       | float in [0, 1e6]           | 0.01     | attacker penalty per energy  |
    | false_alarm_cost  | float in [0, 1e6]           | 0.1      | defender penalty per false   |
    |                   |                             |          | alarm                        |
    | freq_scale_hz     | float in [1e-6, 1e6]        | 0.1      | frequency deviation costing  |
    |                   |                             |          | as much as 1.0 of band       |
    | twin              | None or bool                | None     | run the attack-free twin     |
    |                   |                             |          | (None: when the attacker     |
    |                   |                             |          | learns)                      |

    ``reset(options={"attack": name})`` forces the scripted attack of the episode (the index
    draw still happens, so the other draws stay those of the seed). Options that are not a dict
    are a TypeError, a misspelt key (``"atack"``) a ValueError naming the allowed keys, any other
    unknown key is ignored with a warning. ``step`` takes a dict {agent: action} with an action
    for every live agent and no other key; anything but a dict is a TypeError.

    ## Version history

    * v0: initial version (rhpc-env 0.1.0, not released yet: changed in place). Changed within
      v0, so that results before it are not comparable: the scenarios' default physics became
      the dynamic RMS model (was quasi-static), episodes 10 s (were 6 s), the secondary step
      size c = 0.05 (was 0.3) and the GFL lag 50 ms (``physics: quasi_static`` with c = 0.3
      and ``episode_steps: 600`` gives the old dynamics back). Added within v0 (observations,
      rewards and dynamics unchanged): the ``info`` argument ("flat", "minimal"),
      ``max_cycles`` and the attacker's ``injection_form`` "hold";
      the option ``rate_form=True`` became ``injection_form="rate"``. Stricter within v0
      (what runs is unchanged): every option is type- and range-checked, an action must have
      its space's shape exactly, and the Gymnasium ids register no ``max_episode_steps`` (the
      views truncate at ``episode_steps`` themselves, which ``env.spec`` reports). Arithmetic
      within v0: the LSTM's tanh and gate products and the power flow's Z-bus became
      machine-independent compiled code (trajectories move by float32 rounding, 1e-9 to 1e-7,
      and bit for bit the same on every BLAS kernel and CPU); the option ``blas_threads`` is
      gone with the BLAS calls it limited (passing it says so). Restructured within v0
      (observations, rewards and trajectories bit for bit unchanged): an option's refusal is
      a ``ConfigTypeError`` (a TypeError) or ``ConfigError`` (a ValueError) in the project's
      one format, "NAME must be ALLOWED, got TYPE VALUE".
    """

    metadata = {
        "name": "rhpc_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        config: str | Path | ScenarioConfig = "islanded",
        *,
        agents: tuple[str, ...] | list[str] = ROLES,
        render_mode: str | None = None,
        info: str = "full",
        max_cycles: int | None = None,
        **options: Any,
    ) -> None:
        unknown = [a for a in agents if a not in ROLES]
        if unknown or not agents:
            raise ValueError(f"agents must be a non-empty subset of {list(ROLES)}, got {agents}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.info_mode = check_info_mode(info)
        if max_cycles is not None:
            steps = options.get("episode_steps")
            if steps is not None and steps != max_cycles:
                raise ValueError(f"max_cycles = {max_cycles} and episode_steps = {steps} are the "
                                 "same setting (the episode length): give one of them")
            options["episode_steps"] = max_cycles
        self.core = RHPCCore(config, 1, learners=tuple(agents),
                             options=EnvOptions.from_kwargs(**options), batched_actions=False)
        self.possible_agents = list(self.core.learners)
        self.agents: list[str] = []
        self.render_mode = render_mode
        self._obs_spaces = {a: self.core.observation_spaces[a] for a in self.possible_agents}
        self._act_spaces = {a: self.core.action_spaces[a] for a in self.possible_agents}
        n = self.core.N
        self.state_space = spaces.Box(-1e6, 1e6, (4 * n + 2,), np.float32)
        self._np_random: np.random.Generator | None = None
        self.np_random_seed: int | None = None
        self._renderer = None
        if render_mode is not None:
            from rhpc_env.envs.render import EpisodeRenderer

            self._renderer = EpisodeRenderer(self.core, render_mode)

    @property
    def observation_spaces(self) -> dict[str, spaces.Box]:
        return self._obs_spaces

    @property
    def action_spaces(self) -> dict[str, spaces.Box]:
        return self._act_spaces

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    @property
    def np_random(self) -> np.random.Generator:
        """The env's generator (created from OS entropy if reset was never seeded)."""
        if self._np_random is None:
            self._np_random, self.np_random_seed = seeding.np_random()
        return self._np_random

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None or self._np_random is None:
            self._np_random, self.np_random_seed = seeding.np_random(seed)
        self.core.rngs[0] = self._np_random
        self.core.reset(options)
        self.agents = list(self.possible_agents)
        if self._renderer is not None:
            self._renderer.reset()
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("the episode is over (no live agents): call reset()")
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions must be a dict {{agent: action}} for the agents "
                            f"{self.agents}, got {type(actions).__name__}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for {missing}; every live agent acts each step")
        if len(actions) != len(self.agents):
            unknown = [a for a in actions if a not in self.agents]
            raise ValueError(f"actions for {unknown}, which are not agents of this env; its "
                             f"agents are {self.agents}")
        rewards, terminated, truncated = self.core.step(
            actions.get("attacker"), actions.get("defender"))
        obs = self._observations()
        infos = self._infos()
        term, trunc = bool(terminated[0]), bool(truncated[0])
        agents = self.agents
        rew = {a: float(rewards[a][0]) for a in agents}
        terms = dict.fromkeys(agents, term)
        truncs = dict.fromkeys(agents, trunc)
        if term or trunc:
            self.agents = []
        if self._renderer is not None:
            self._renderer.record()
        return obs, rew, terms, truncs, infos

    def _observations(self) -> dict[str, np.ndarray]:
        return {a: self.core.observe(a)[0] for a in self.possible_agents}

    def _infos(self) -> dict[str, dict[str, Any]]:
        info = self.core.info(0, self.info_mode)
        return {a: dict(info) for a in self.possible_agents}

    def render(self) -> np.ndarray | None:
        if self._renderer is None:
            from gymnasium import logger

            logger.warn("render() called without a render_mode (pass render_mode='rgb_array')")
            return None
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()

    def state(self) -> np.ndarray:
        """Global state for centralised critics: the attacker's "full" features (x, activation,
        ref) of the current step, float32 (2 N + 2 N + 2 values, ``state_space``)."""
        st = self.core.state
        out = np.concatenate([st.x[0].ravel(), st.act[0].ravel(), st.ref[0]])
        return np.clip(np.nan_to_num(out), -1e6, 1e6).astype(np.float32)


def parallel_env(
    config: str | Path | ScenarioConfig = "islanded", **kwargs: Any
) -> RHPCParallelEnv:
    """The PettingZoo ParallelEnv (see :class:`RHPCParallelEnv` for the arguments)."""
    return RHPCParallelEnv(config, **kwargs)


def env(config: str | Path | ScenarioConfig = "islanded", **kwargs: Any):
    """The AEC version, by ``pettingzoo.utils.conversions.parallel_to_aec`` (attacker first)."""
    return parallel_to_aec(parallel_env(config, **kwargs))


__all__ = ["RHPCParallelEnv", "env", "parallel_env"]
