"""The env params: everything constant for a scenario and its options (gymnax's ``EnvParams``).

Owns :class:`EnvParams` and its construction (:func:`make_env_params`): the resolved scenario
and its simulator params (``sim.SimParams``, memoised: :func:`cached_params`), who learns, the
batch layout (B envs, their attack-free twins), the scripted attack suite, the attacker's
fixed slots and the defender's links, the spaces, observation layouts and bounds, and the
scales the kernels read. Nothing here changes while the envs step; what does is
:class:`rhpc_env.envs.state.EnvState`.

Layout of the sim batch. Rows 0..B-1 are the environments; when the attacker learns (or
``twin``), rows B..2B-1 are their attack-free twins (``attacked`` False), which get the same
random draws and defender actions: their increments are the reference of the attacker's damage.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from gymnasium import logger, spaces

from rhpc_env import sim
from rhpc_env.config import ScenarioConfig, load_config
from rhpc_env.config.fields import Int
from rhpc_env.cyber.attacks import first_attack_step
from rhpc_env.envs.kernels import Costs, Slots
from rhpc_env.envs.options import EnvOptions, resolve_config
from rhpc_env.envs.spec import INJECTION_FORMS, ROLES, Layout, action_dims, build_layout
from rhpc_env.envs.suite import NONE, AttackSuite, resolve_attack_names
from rhpc_env.errors import ConfigError

MAX_DRAW_BYTES = 16 * 2**30
"""Most memory the batch's per-episode random draws (delays, losses, load paths) may take."""


@functools.lru_cache(maxsize=16)
def cached_params(cfg: ScenarioConfig, predictor: str) -> sim.SimParams:
    """``sim.make_params`` memoised per (scenario, predictor): SimParams is immutable and costs
    ~0.6 s to build (a pandapower run and the dispatch). Envs of one process share it (the LSTM
    predictor keeps scratch buffers: step envs of one process from one thread at a time;
    vectorise across processes with SubprocVecEnv / AsyncVectorEnv, which copy it)."""
    return sim.make_params(cfg, predictor=predictor)


@dataclass(frozen=True, eq=False)
class EnvParams:
    """The constant part of B envs (see the module docstring); arrays are not to be written."""

    cfg: ScenarioConfig
    sim: sim.SimParams
    options: EnvOptions
    learners: tuple[str, ...]
    attacker_learns: bool  # the attacker's actions come from outside (else the scripted suite)
    defender_learns: bool  # the defender's actions come from outside (else the scenario's sigma)
    num_envs: int
    rows: int  # of the sim batch: 2 B with the twins, else B
    suite: AttackSuite | None
    attack_names: tuple[str, ...]
    fixed_slots: Slots | None  # (S,) each: the fixed compromised links, None: drawn at reset
    n_slots: int
    link_recv: np.ndarray  # (E,) the defender's links, row-major in the adjacency
    link_send: np.ndarray
    sigma_ref: np.ndarray  # (3,) the scenario's sigma
    sigma_ref_flat: np.ndarray  # (3,) or (3 N,) per action value
    inv_std: np.ndarray  # (2,) 1 / detectors.residual_std
    dg_bus: np.ndarray  # (B, N)
    attacked: np.ndarray  # (rows,) bool
    first_attack_step: int  # the first step k whose injection acts (k dt >= fdi.start_s)
    form: int  # INJECTION_FORMS code
    layouts: dict[str, Layout]
    bounds: dict[str, tuple[np.ndarray, np.ndarray]]  # the spaces' float32 bounds, as float64
    observation_spaces: dict[str, spaces.Box]
    action_spaces: dict[str, spaces.Box]
    action_shapes: dict[str, tuple[int, ...]]  # what ``step`` takes per learner
    action_what: dict[str, str]  # how an action's error names it
    costs: Costs

    @property
    def twin(self) -> bool:
        """The batch holds the attack-free twins."""
        return self.rows > self.num_envs

    @property
    def n_dg(self) -> int:
        """N, the DGs."""
        return self.cfg.n_dg

    @property
    def n_links(self) -> int:
        """E, the defender's links."""
        return len(self.link_recv)

    @property
    def horizon(self) -> int:
        """T, the episode's steps."""
        return self.cfg.episode_steps

    @property
    def dt(self) -> float:
        """The step, s."""
        return self.cfg.dt_s

    @property
    def start_s(self) -> float:
        """``fdi.start_s``: injections act from this time on."""
        return self.cfg.fdi.start_s

    @property
    def adjacency(self) -> np.ndarray:
        """(N, N) bool, adj[i, j]: receiver i hears sender j."""
        return self.sim.graph.adj

    @property
    def names(self) -> list[str]:
        """The DGs' names."""
        return self.sim.graph.names


def _check_attack_window(cfg: ScenarioConfig) -> None:
    """A learning attacker needs at least one step at which its injections act."""
    start, steps, dt = first_attack_step(cfg.fdi.start_s, cfg.dt_s), cfg.episode_steps, cfg.dt_s
    if start >= steps:
        raise ConfigError(
            f"fdi.start_s = {cfg.fdi.start_s:g} s is step {start}, past the episode's last step "
            f"{steps - 1} (episode_steps = {steps}, dt = {dt:g} s): the attacker would never act "
            f"and its reward would always be 0. Use episode_steps > {start} or fdi.start_s <= "
            f"{(steps - 1) * dt:g} s")


def _suite(scenario: ScenarioConfig, cfg: ScenarioConfig, options: EnvOptions,
           ) -> tuple[AttackSuite | None, tuple[str, ...]]:
    """The scripted attacks of a non-learning attacker (None: only "none") and their names."""
    names = resolve_attack_names(options.attacks, scenario)
    suite = AttackSuite(names, cfg) if any(name != NONE for name in names) else None
    if suite is not None and first_attack_step(cfg.fdi.start_s, cfg.dt_s) >= cfg.episode_steps:
        logger.warn(f"fdi.start_s = {cfg.fdi.start_s:g} s lies past the episode's last step "
                    f"(episode_steps = {cfg.episode_steps}, dt = {cfg.dt_s:g} s): the scripted "
                    "attacks never act")
    return suite, names


def _fixed_slots(cfg: ScenarioConfig, names: list[str], adj: np.ndarray) -> Slots | None:
    """The slots of the fixed list ``fdi.links`` (a link not in the graph or a duplicate is
    invalid), or None when the links are drawn at reset."""
    if cfg.fdi.links is None:
        return None
    seen: set[tuple[int, int]] = set()
    recv, send, valid = [], [], []
    for src, dst in cfg.fdi.links:
        i, j = names.index(dst), names.index(src)
        recv.append(i)
        send.append(j)
        valid.append(bool(adj[i, j]) and (i, j) not in seen)
        seen.add((i, j))
    return Slots(np.array(recv, int), np.array(send, int), np.array(valid, bool))


def _spaces(layouts: dict[str, Layout], dims: dict[str, int],
            ) -> tuple[dict[str, spaces.Box], dict[str, spaces.Box]]:
    """The observation spaces (float32 bounds of the layouts) and the action spaces."""
    obs = {role: spaces.Box(lay.low.astype(np.float32), lay.high.astype(np.float32),
                            lay.low.shape, np.float32) for role, lay in layouts.items()}
    act = {role: spaces.Box(-1.0, 1.0, (max(dim, 1),), np.float32) for role, dim in dims.items()}
    return obs, act


def make_env_params(
    config: str | Path | ScenarioConfig,
    num_envs: int,
    learners: Sequence[str] = ROLES,
    options: EnvOptions | None = None,
    attack_window: bool = True,
    batched_actions: bool = True,
) -> EnvParams:
    """The params of ``num_envs`` envs (arguments as :class:`rhpc_env.envs.core.RHPCCore`'s),
    every scenario-dependent option checked."""
    options = options or EnvOptions()
    learners = tuple(r for r in ROLES if r in tuple(learners))
    b = Int(1).check("num_envs", num_envs)
    if not batched_actions and b != 1:
        raise ValueError(f"unbatched actions need num_envs = 1, got {b}")
    scenario = config if isinstance(config, ScenarioConfig) else load_config(config)
    cfg = resolve_config(scenario, options)
    params = cached_params(cfg, options.predictor or cfg.control.predictor)
    n, steps = cfg.n_dg, cfg.episode_steps
    attacker_learns = "attacker" in learners
    if attack_window and attacker_learns:
        _check_attack_window(cfg)
    suite, attack_names = (None, ()) if attacker_learns else _suite(scenario, cfg, options)
    if suite is not None:
        params = dataclasses.replace(params, attack=suite)
    twin = attacker_learns if options.twin is None else bool(options.twin)
    if attacker_learns and not twin:
        raise ValueError("the learning attacker's reward needs the attack-free twin "
                         "(twin=True)")
    rows = 2 * b if twin else b
    draw_bytes = rows * steps * (9 * n * n + 17)  # int64 delays, bool losses, load path
    if draw_bytes > MAX_DRAW_BYTES:
        raise ValueError(
            f"num_envs = {b} x episode_steps = {steps} needs {draw_bytes / 2**30:.1f} GiB "
            f"for the episodes' random draws, over the {MAX_DRAW_BYTES / 2**30:.0f} GiB limit:"
            " use fewer envs or shorter episodes")
    adj, names = params.graph.adj, params.graph.names
    fixed = _fixed_slots(cfg, names, adj)
    n_slots = n * cfg.fdi.per_node if fixed is None else len(fixed.recv)
    if attacker_learns and n_slots == 0:
        raise ValueError("the attacker has no compromised link (fdi.per_node = 0 or no links)")
    link_recv, link_send = (a.astype(int) for a in np.nonzero(adj))
    sigma_ref = np.asarray(params.sigma, dtype=float)
    if options.sigma_max < sigma_ref.max():
        raise ValueError(f"sigma_max = {options.sigma_max} must be >= the scenario's sigma "
                         f"{sigma_ref.tolist()}")
    sizes = {"S": n_slots, "N": n, "E": len(link_recv)}
    layouts = {"attacker": build_layout("attacker", sizes, options.knowledge == "full"),
               "defender": build_layout("defender", sizes)}
    observation_spaces, action_spaces = _spaces(
        layouts, action_dims(n_slots, n, options.sigma_per_node))
    batch = (b,) if batched_actions else ()
    return EnvParams(
        cfg=cfg, sim=params, options=options, learners=learners,
        attacker_learns=attacker_learns, defender_learns="defender" in learners, num_envs=b,
        rows=rows,
        suite=suite, attack_names=attack_names, fixed_slots=fixed, n_slots=n_slots,
        link_recv=link_recv, link_send=link_send, sigma_ref=sigma_ref,
        sigma_ref_flat=np.ascontiguousarray(
            np.tile(sigma_ref, n) if options.sigma_per_node else sigma_ref),
        inv_std=1.0 / np.asarray(cfg.detectors.residual_std, dtype=float),
        dg_bus=np.broadcast_to(params.feeder.dg_bus, (b, n)),
        attacked=np.concatenate([np.ones(b, bool), np.zeros(rows - b, bool)]),
        first_attack_step=first_attack_step(cfg.fdi.start_s, cfg.dt_s),
        form=INJECTION_FORMS[options.injection_form], layouts=layouts,
        bounds={r: (space.low.astype(np.float64), space.high.astype(np.float64))
                for r, space in observation_spaces.items()},
        observation_spaces=observation_spaces, action_spaces=action_spaces,
        action_shapes={r: batch + space.shape for r, space in action_spaces.items()},
        action_what={r: f"the {r} action ({f'{b} envs x ' if batched_actions else ''}its action "
                        f"space {space.shape})" for r, space in action_spaces.items()},
        costs=Costs(1.0 / options.freq_scale_hz, 1.0 / options.phi_max**2,
                    float(options.lambda_alarm), float(options.energy_cost),
                    float(options.false_alarm_cost)),
    )


__all__ = ["MAX_DRAW_BYTES", "EnvParams", "cached_params", "make_env_params"]
