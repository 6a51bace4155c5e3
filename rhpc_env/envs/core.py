"""The batched RL core: B environments over one ``rhpc_env.sim`` batch, actions in, arrays out.

Every RL front end of the project (the PettingZoo ``ParallelEnv`` with B = 1, the Gymnasium
single-agent views with B = 1, the Gymnasium ``VectorEnv`` and the Stable-Baselines3 ``VecEnv``
with B = N) is a thin layer over :class:`RHPCCore`, so they share one definition of the spaces,
observations, rewards and episode ends. The specification of those (tables, reward formulas,
episode end, options) is the docstring of :class:`rhpc_env.envs.parallel.RHPCParallelEnv`.

Layout of the sim batch. Rows 0..B-1 are the environments; when the attacker learns, rows
B..2B-1 are their attack-free twins (``attacked`` False): env b and its twin are reset from
generators in the same state (the twin's is a deep copy of env b's ``np_random`` taken just
before ``sim.reset`` draws from it), so they see the same load path, delays, packet losses and
compromised links, and the twin gets the same defender action (sigma) each step. The twin's
increments are the reference of the attacker's damage.

Randomness. Env b draws only from its own generator ``rngs[b]`` (seeded by ``reset(seed=...)``
of the front end; a vector env seeds member b with seed + b, as Gymnasium and SB3 do), in this
order at each episode start: the scripted-attack index (only when the non-learning attacker has
more than one attack to choose from), then everything ``sim.reset`` draws (load path, delays,
losses, compromised links, attack signs/phases). Nothing reads global numpy or torch state, so
one seed gives one trajectory, bit for bit alone or in a batch (every row's arithmetic is its
own) and on every machine (no BLAS or numpy SIMD transcendental on the path: see
:mod:`rhpc_env.control.predictor` and :mod:`rhpc_env.grid.powerflow`). Per-env restarts use
``sim.reset_members``.

Performance. One step is one ``sim.step`` on the whole batch plus a compiled kernel each for
the attacker's injection, the defender's sigma, the rewards and each role's observation
(:mod:`rhpc_env.envs.kernels`, numpy's arithmetic bit for bit; no Python loop over the batch;
numpy's per-call overhead made those ~200 us of a B = 1 step).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from gymnasium import logger, spaces
from gymnasium.utils import seeding
from numba.core import event

from rhpc_env import sim
from rhpc_env.config import MAX_EPISODE_STEPS, ScenarioConfig, load_config
from rhpc_env.control import attention as att
from rhpc_env.cyber.attacks import list_attacks
from rhpc_env.envs import kernels
from rhpc_env.envs.suite import NONE, AttackSuite, resolve_attack_names
from rhpc_env.errors import ConfigError

ROLES = ("attacker", "defender")
OBS_CLIP = 1e6
"""Observation features are clipped to [-OBS_CLIP, OBS_CLIP] (NaN -> 0)."""
TERM_CLIP = 10.0
"""Every non-negative reward term is clipped to [0, TERM_CLIP] (NaN -> TERM_CLIP)."""
PHI_CAP = 1e15
"""The learned attacker's injection is clipped to +-PHI_CAP (x units)."""
MAX_DRAW_BYTES = 16 * 2**30
"""Most memory the batch's per-episode random draws (delays, losses, load paths) may take."""
_T_EPS = 1e-9

_USE_CONFIG = "config"
RESET_OPTIONS = ("attack",)
"""The keys of ``reset(options=...)`` the core reads (the vector envs add ``reset_mask``)."""
INFO_MODES = ("full", "flat", "minimal")
"""The front ends' ``info`` argument: "full" the nested dict of the spec, "flat" the same content
one level deep with only numbers and numpy arrays (keys ``"grid.vm_pu"``, ``"reward_terms.band"``,
``"attack_id"``), "minimal" an empty dict (the cheapest)."""
TERM_NAMES = ("damage", "own_alarms", "energy", "band", "tracking", "freq", "false_alarms")
"""Every reward term, in the (stable) order of the flat info."""


def check_info_mode(mode: Any) -> str:
    """``mode`` if it is one of :data:`INFO_MODES`, else a ValueError naming them."""
    if mode not in INFO_MODES:
        raise ValueError(f"info must be one of {list(INFO_MODES)}, got {mode!r}")
    return mode


INJECTION_FORMS = {"direct": 0, "rate": 1, "hold": 2}
"""The attacker's action forms (see the ParallelEnv docstring) and their kernel codes."""

REMOVED_OPTIONS = {
    "rate_form": "pass injection_form='rate' (rate_form=True) or 'direct'",
    "blas_threads": "nothing in reset or step calls BLAS any more (the LSTM and the power flow "
                    "are compiled), so there is nothing to limit: drop the argument",
}
"""Env options that no longer exist, with what to pass instead."""


OPTION_LIMIT = 1e6
"""Upper end of the float options' ranges but ``phi_max``'s (``sigma_max``, the reward costs,
``freq_scale_hz``): far above any useful value, and low enough that nothing derived from them
overflows inside ``step``."""
OPTION_FLOOR = 1e-6
"""Lower end of the positive float options' ranges (``phi_max``, ``sigma_max``,
``freq_scale_hz``), whose reciprocals the step uses."""


@dataclass(frozen=True)
class Rule:
    """What a scalar env option accepts: a ``kind`` of value in [low, high] (None: unbounded),
    or None where ``optional``.

    Kinds: "bool" (``bool`` or ``numpy.bool_``), "int" (``int`` or a numpy integer; neither a
    bool nor a float, not even an integral one such as 300.0, as the scenario loader), "float"
    (any real number but a bool, finite, in [low, high]) and "choice" (one of ``choices``).
    """

    kind: Literal["bool", "int", "float", "choice"]
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    optional: bool = False

    def describe(self) -> str:
        """The allowed values in words, e.g. "an integer in [1, 1000000] or None"."""
        if self.kind == "choice":
            items = (["None"] if self.optional else []) + [repr(c) for c in self.choices]
            return "one of " + ", ".join(items[:-1]) + " or " + items[-1]

        def number(x: float) -> str:
            return str(int(x)) if self.kind == "int" else f"{x:g}"

        text = {"bool": "a bool (True or False)", "int": "an integer",
                "float": "a finite number"}[self.kind]
        if self.kind == "float" and self.low > 0:
            text += " > 0,"
        if self.high is not None:
            text += f" in [{number(self.low)}, {number(self.high)}]"
        elif self.low is not None:
            text += f" >= {number(self.low)}"
        return text + (" or None" if self.optional else "")


def check_option(name: str, value: Any, rule: Rule) -> Any:
    """``value`` as a plain Python bool, int, float or str if ``rule`` allows it (numpy scalars
    are converted); else a TypeError (a value of the wrong type) or a ValueError (out of the
    range, or not one of the choices), its message naming the option and what it allows."""
    if value is None and rule.optional:
        return None
    message = f"{name} must be {rule.describe()}, got {type(value).__name__} {value!r}"
    if rule.kind == "choice":
        if not isinstance(value, str):
            raise TypeError(message)
        if value not in rule.choices:
            raise ValueError(message)
        return str(value)
    is_bool = isinstance(value, (bool, np.bool_))
    if rule.kind == "bool":
        if not is_bool:
            raise TypeError(message)
        return bool(value)
    types = (int, np.integer) if rule.kind == "int" else (int, float, np.integer, np.floating)
    if is_bool or not isinstance(value, types):
        raise TypeError(message)
    # "not >=" and "not <=" also refuse NaN; every float rule has both bounds, so +-inf too
    if (rule.low is not None and not value >= rule.low) or (
            rule.high is not None and not value <= rule.high):
        raise ValueError(message)
    return int(value) if rule.kind == "int" else float(value)


OPTION_RULES: dict[str, Rule] = {
    "predictor": Rule("choice", choices=("hold", "lstm"), optional=True),
    "per_node": Rule("int", 0, optional=True),
    "episode_steps": Rule("int", 1, MAX_EPISODE_STEPS, optional=True),
    "phi_max": Rule("float", OPTION_FLOOR, PHI_CAP),  # the cap on the injection itself
    "injection_form": Rule("choice", choices=tuple(INJECTION_FORMS)),
    "knowledge": Rule("choice", choices=("links", "full")),
    "sigma_max": Rule("float", OPTION_FLOOR, OPTION_LIMIT),
    "sigma_per_node": Rule("bool"),
    "lambda_alarm": Rule("float", 0.0, OPTION_LIMIT),
    "energy_cost": Rule("float", 0.0, OPTION_LIMIT),
    "false_alarm_cost": Rule("float", 0.0, OPTION_LIMIT),
    "freq_scale_hz": Rule("float", OPTION_FLOOR, OPTION_LIMIT),
    "twin": Rule("bool", optional=True),
}
"""The scalar env options' rules (``attacks`` and ``compromised_links`` have their own checks:
:func:`check_attacks`, :func:`check_links`)."""


def check_attacks(value: Any) -> str | tuple[str, ...] | None:
    """The ``attacks`` option: None, ``"suite"``, or one attack or a non-empty list of attacks,
    each ``"none"``, a packaged name (:func:`rhpc_env.cyber.attacks.list_attacks`) or the path of
    an existing YAML file; else a TypeError or ValueError naming the option and the names."""
    if value is None or (isinstance(value, str) and value == "suite"):
        return value
    names = (value,) if isinstance(value, str) else value
    packaged = list_attacks()
    allowed = (f"None, 'suite', 'none', a packaged attack {packaged}, a YAML file, or a "
               "non-empty list of these (without 'suite')")
    if not isinstance(names, (list, tuple)) or not names or not all(
            isinstance(n, str) for n in names):
        raise TypeError(f"attacks must be {allowed}; got {type(value).__name__} {value!r}")
    for name in names:
        if Path(name).suffix in (".yaml", ".yml"):
            if not Path(name).is_file():
                raise ValueError(f"attacks names the file {name!r}, which does not exist")
        elif name != NONE and name not in packaged:
            raise ValueError(f"attacks must be {allowed}; got the unknown attack {name!r}")
    return str(value) if isinstance(value, str) else tuple(str(n) for n in names)


def check_links(value: Any) -> Any:
    """The ``compromised_links`` option: ``"config"``, None, or a list of (sender, receiver)
    pairs of two different DG names, returned as a tuple of tuples (the names are checked
    against the scenario by :func:`resolve_config`); else a TypeError or ValueError."""
    if value is None or (isinstance(value, str) and value == _USE_CONFIG):
        return value
    message = (f"compromised_links must be 'config', None or a list of (sender, receiver) "
               f"pairs of DG names, got {type(value).__name__} {value!r}")
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise TypeError(message)
    pairs = []
    for pair in value:
        if not (isinstance(pair, (list, tuple, np.ndarray)) and len(pair) == 2
                and all(isinstance(end, str) for end in pair)):
            raise TypeError(message)
        if pair[0] == pair[1]:
            raise ValueError(f"compromised_links: ({pair[0]!r}, {pair[1]!r}) is no link; a "
                             "sender and a different receiver are needed")
        pairs.append((str(pair[0]), str(pair[1])))
    return tuple(pairs)


@dataclass(frozen=True)
class EnvOptions:
    """Keyword options shared by every front end (see the ParallelEnv docstring, "Arguments").

    Checked at construction (:data:`OPTION_RULES`, :func:`check_attacks`, :func:`check_links`):
    a value of the wrong type is a TypeError, one out of its range a ValueError, each naming
    the option and what it allows; numpy scalars are stored as Python ones."""

    predictor: str | None = None
    attacks: str | tuple[str, ...] | None = None
    compromised_links: Any = _USE_CONFIG
    per_node: int | None = None
    episode_steps: int | None = None
    phi_max: float = 1.0
    injection_form: Literal["direct", "rate", "hold"] = "direct"
    knowledge: Literal["links", "full"] = "links"
    sigma_max: float = 10.0
    sigma_per_node: bool = False
    lambda_alarm: float = 0.1
    energy_cost: float = 0.01
    false_alarm_cost: float = 0.1
    freq_scale_hz: float = 0.1
    twin: bool | None = None

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> EnvOptions:
        """The options from an env constructor's keyword arguments; an unknown name is a
        TypeError listing the options (and the closest one, for a typo)."""
        names = [f.name for f in dataclasses.fields(cls)]
        for key in kwargs:
            if key in REMOVED_OPTIONS:
                raise TypeError(f"got an unexpected keyword argument {key!r}: the env option "
                                f"{key!r} was removed; {REMOVED_OPTIONS[key]}")
            if key not in names:
                close = difflib.get_close_matches(key, names, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                # Python's own wording first: libraries that probe optional keywords (TorchRL's
                # GymEnv passes frameskip) match "unexpected keyword argument '<name>'".
                raise TypeError(f"got an unexpected keyword argument {key!r}: unknown env option "
                                f"{key!r}{hint}; the options are {names}")
        return cls(**kwargs)

    def __post_init__(self) -> None:
        for name, rule in OPTION_RULES.items():
            object.__setattr__(self, name, check_option(name, getattr(self, name), rule))
        object.__setattr__(self, "attacks", check_attacks(self.attacks))
        object.__setattr__(self, "compromised_links", check_links(self.compromised_links))


def resolve_config(cfg: ScenarioConfig, options: EnvOptions) -> ScenarioConfig:
    """The scenario with the options that change it applied (validated).

    The options that depend on the scenario are checked here, each error naming the option:
    ``compromised_links`` must name the scenario's DGs and ``per_node`` must not exceed its
    ``fdi.f`` (the f-local bound). ``fdi.attack`` is cleared: scripted attacks are run by the
    core's :class:`AttackSuite` (whose names :func:`rhpc_env.envs.suite.resolve_attack_names`
    takes from the scenario before this).
    """
    fdi = cfg.fdi
    names = [dg.name for dg in cfg.dgs]
    if options.compromised_links != _USE_CONFIG:
        for k, (src, dst) in enumerate(options.compromised_links or ()):
            if src not in names or dst not in names:
                raise ConfigError(f"compromised_links[{k}] = ({src!r}, {dst!r}) must name two "
                                  f"DGs of the scenario, {names}")
        fdi = dataclasses.replace(fdi, links=options.compromised_links)
    if options.per_node is not None:
        if options.per_node > fdi.f:
            raise ConfigError(f"per_node = {options.per_node} exceeds the scenario's fdi.f = "
                              f"{fdi.f} (the f-local bound: at most f compromised links per "
                              f"receiver); allowed range is [0, {fdi.f}]")
        fdi = dataclasses.replace(fdi, per_node=options.per_node)
    changes: dict[str, Any] = {"fdi": dataclasses.replace(fdi, attack=None)}
    if options.episode_steps is not None:
        changes["episode_steps"] = options.episode_steps
    return cfg.replace(**changes)


@functools.lru_cache(maxsize=16)
def cached_params(cfg: ScenarioConfig, predictor: str) -> sim.SimParams:
    """``sim.make_params`` memoised per (scenario, predictor): SimParams is immutable and costs
    ~0.6 s to build (a pandapower run and the dispatch). Envs of one process share it (the LSTM
    predictor keeps scratch buffers: step envs of one process from one thread at a time;
    vectorise across processes with SubprocVecEnv / AsyncVectorEnv, which copy it)."""
    return sim.make_params(cfg, predictor=predictor)


def action_to_sigma(a: np.ndarray, sigma_ref: np.ndarray, sigma_max: float) -> np.ndarray:
    """Defender action in [-1, 1] -> sigma in [0, sigma_max], piecewise linear through the
    reference: a = -1 -> 0, a = 0 -> sigma_ref (exactly), a = 1 -> sigma_max."""
    a = np.asarray(a, dtype=float)
    return np.where(a <= 0.0, sigma_ref * (1.0 + a), sigma_ref + a * (sigma_max - sigma_ref))


def sigma_to_action(sigma: np.ndarray, sigma_ref: np.ndarray, sigma_max: float) -> np.ndarray:
    """Inverse of :func:`action_to_sigma` (sigma clipped to [0, sigma_max] first)."""
    s = np.clip(np.asarray(sigma, dtype=float), 0.0, sigma_max)
    ref = np.asarray(sigma_ref, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        low = np.where(ref > 0, s / np.where(ref > 0, ref, 1.0) - 1.0, 0.0)
        span = sigma_max - ref
        high = np.where(span > 0, (s - ref) / np.where(span > 0, span, 1.0), 0.0)
    return np.clip(np.where(s <= ref, low, high), -1.0, 1.0)


def reset_options(options: Any, allowed: Sequence[str]) -> dict[str, Any]:
    """``reset(options=...)`` as a dict: None -> {}; anything but a mapping is a TypeError.

    An unknown key close to an allowed one (a typo, ``"atack"``) is a ValueError naming both;
    any other unknown key is ignored with a warning (PettingZoo's API test passes
    ``{"options": 1}`` and expects it to be accepted, as Gymnasium envs do).
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise TypeError(f"reset options must be a dict (keys {list(allowed)}) or None, got "
                        f"{type(options).__name__} {options!r}")
    for key in options:
        if key in allowed:
            continue
        close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
        if close:
            raise ValueError(f"unknown reset option {key!r} (did you mean {close[0]!r}?); "
                             f"allowed keys are {list(allowed)}")
        logger.warn(f"reset option {key!r} is not used; the allowed keys are {list(allowed)}")
    return dict(options)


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


COMPILE_NOTICE = ("rhpc_env: numba is compiling the simulator's kernels (the first run after an "
                  "install or a change of the code: about a minute; cached for later runs)")
"""The line :func:`announce_compilation` prints (to stderr) when the kernels compile."""


class _CompileNotice(event.Listener):
    """Prints :data:`COMPILE_NOTICE` once, when numba starts compiling a function of rhpc_env:
    numba raises "numba:compile" only for a real compilation, never for a load from its cache."""

    def __init__(self) -> None:
        self.said = False

    def on_start(self, ev: event.Event) -> None:
        module = getattr(ev.data["dispatcher"].py_func, "__module__", "") or ""
        if not self.said and module.startswith("rhpc_env"):
            self.said = True
            print(COMPILE_NOTICE, file=sys.stderr, flush=True)

    def on_end(self, ev: event.Event) -> None:
        """Nothing to say at the end."""


@functools.cache
def announce_compilation() -> None:
    """From now on, say once on stderr when numba compiles a kernel of rhpc_env (a cold cache:
    the first env after an install, or after an edit of a kernel's module); silent when every
    kernel loads from numba's cache. Called by every env's constructor; once per process."""
    event.register("numba:compile", _CompileNotice())


@dataclass
class _Source:
    """The per-link arrays of the last step (or reset) that observations and info read, (B, ...)."""

    fresh: np.ndarray  # (B, N, N) bool
    delivered: np.ndarray  # (B, N, N, 2) true value carried (where fresh)
    used: np.ndarray  # (B, N, N, 2)
    residual: np.ndarray  # (B, N, N, 2)
    weights: np.ndarray  # (B, N, N)
    chi2: np.ndarray  # (B, N, N) bool alarms
    cusum: np.ndarray
    attention: np.ndarray
    any: np.ndarray
    phi: np.ndarray  # (B, N, N, 2) injection applied


@dataclass(frozen=True)
class Field:
    """One feature of an observation item: ``width`` values in [low, high]."""

    name: str
    width: int
    low: float
    high: float
    meaning: str


@dataclass(frozen=True)
class Group:
    """``count`` consecutive items (slots, links, nodes; 1 for global features) of the same
    ``fields``, starting at index ``start`` of the observation vector."""

    name: str
    count: int
    fields: tuple[Field, ...]
    start: int

    @property
    def item_width(self) -> int:
        return sum(f.width for f in self.fields)

    @property
    def stop(self) -> int:
        return self.start + self.count * self.item_width


def _build_layout(
    spec: list[tuple[str, int, list[Field]]],
) -> tuple[list[Group], np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Groups, per-index bounds and {field name: index array (count, width), squeezed}."""
    groups, lows, highs, index = [], [], [], {}
    start = 0
    for name, count, fields in spec:
        g = Group(name, count, tuple(fields), start)
        groups.append(g)
        item = np.concatenate([np.full(f.width, f.low) for f in fields])
        lows.append(np.tile(item, count))
        highs.append(np.tile(np.concatenate([np.full(f.width, f.high) for f in fields]), count))
        offset = 0
        for f in fields:
            idx = (start + np.arange(count)[:, None] * g.item_width + offset
                   + np.arange(f.width)[None, :])
            if f.width == 1:
                idx = idx[:, 0]
            index[f.name] = idx[0] if count == 1 else idx
            offset += f.width
        start = g.stop
    return groups, np.concatenate(lows), np.concatenate(highs), index


LINK_FIELDS = ("fresh", "chi2", "cusum", "weight", "alarm_chi2", "alarm_cusum", "alarm_attention")
"""The per-link features, in this order, of an attacker slot (after sent, received, phi) and of
a defender link."""


def _where_rows(mask: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    return np.where(mask.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)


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
        options = options or EnvOptions()
        learners = tuple(r for r in ROLES if r in tuple(learners))
        num_envs = check_option("num_envs", num_envs, Rule("int", 1))
        if not batched_actions and num_envs != 1:
            raise ValueError(f"unbatched actions need num_envs = 1, got {num_envs}")
        announce_compilation()
        self.options = options
        self.learners = learners
        self.attacker_learns = "attacker" in learners
        self.defender_learns = "defender" in learners
        scenario = config if isinstance(config, ScenarioConfig) else load_config(config)
        self.cfg = cfg = resolve_config(scenario, options)
        self.params = params = cached_params(cfg, options.predictor or cfg.control.predictor)
        self.B = b = int(num_envs)
        self.N = n = cfg.n_dg
        self.T = cfg.episode_steps
        self.dt = cfg.dt_s
        self.start_s = cfg.fdi.start_s
        if attack_window:
            self._check_attack_window()
        self.adj = params.graph.adj
        self.names = params.graph.names

        # Who attacks: the learner (external injections) or a suite of scripted attacks.
        self.suite: AttackSuite | None = None
        if not self.attacker_learns:
            names = resolve_attack_names(options.attacks, scenario)
            if any(name != NONE for name in names):
                self.suite = AttackSuite(names, cfg)
                self.params = params = dataclasses.replace(params, attack=self.suite)
            self.attack_names = names
        else:
            self.attack_names = ()
        if self.suite is not None and self.first_attack_step >= self.T:
            logger.warn(f"fdi.start_s = {self.start_s:g} s lies past the episode's last step "
                        f"(episode_steps = {self.T}, dt = {self.dt:g} s): the scripted attacks "
                        "never act")
        self.twin = self.attacker_learns if options.twin is None else bool(options.twin)
        if self.attacker_learns and not self.twin:
            raise ValueError("the learning attacker's reward needs the attack-free twin "
                             "(twin=True)")
        self.R = 2 * b if self.twin else b
        draw_bytes = self.R * self.T * (9 * n * n + 17)  # int64 delays, bool losses, load path
        if draw_bytes > MAX_DRAW_BYTES:
            raise ValueError(
                f"num_envs = {b} x episode_steps = {self.T} needs {draw_bytes / 2**30:.1f} GiB "
                f"for the episodes' random draws, over the {MAX_DRAW_BYTES / 2**30:.0f} GiB limit:"
                " use fewer envs or shorter episodes")
        self._attacked = np.concatenate([np.ones(b, bool), np.zeros(self.R - b, bool)])

        # Attacker slots: the fixed list of compromised links, or per_node per receiver.
        fdi = cfg.fdi
        if fdi.links is not None:
            seen: set[tuple[int, int]] = set()
            recv, send, valid = [], [], []
            for src, dst in fdi.links:
                i, j = self.names.index(dst), self.names.index(src)
                recv.append(i)
                send.append(j)
                valid.append(bool(self.adj[i, j]) and (i, j) not in seen)
                seen.add((i, j))
            self._fixed_slots = (np.array(recv, int), np.array(send, int), np.array(valid, bool))
            self.S = len(recv)
        else:
            self._fixed_slots = None
            self.S = n * fdi.per_node
        if self.attacker_learns and self.S == 0:
            raise ValueError("the attacker has no compromised link (fdi.per_node = 0 or no links)")

        # Defender links (receiver i, sender j) in row-major order of adj.
        self.link_recv, self.link_send = (a.astype(int) for a in np.nonzero(self.adj))
        self.E = len(self.link_recv)
        self.sigma_ref = np.asarray(params.sigma, dtype=float)
        if options.sigma_max < self.sigma_ref.max():
            raise ValueError(f"sigma_max = {options.sigma_max} must be >= the scenario's sigma "
                             f"{self.sigma_ref.tolist()}")
        self.att_dim = 2 * self.S
        self.def_dim = 3 * n if options.sigma_per_node else 3
        self._build_spaces()
        batch = (b,) if batched_actions else ()
        self.action_shapes = {r: batch + space.shape for r, space in self.action_spaces.items()}
        self._action_what = {
            r: f"the {r} action ({f'{b} envs x ' if batched_actions else ''}its action space "
               f"{space.shape})" for r, space in self.action_spaces.items()}
        self._inv_std = 1.0 / np.asarray(cfg.detectors.residual_std, dtype=float)
        self._sigma_ref_flat = np.ascontiguousarray(
            np.tile(self.sigma_ref, n) if options.sigma_per_node else self.sigma_ref)
        self._dg_bus = np.broadcast_to(params.feeder.dg_bus, (b, n))
        self._inj = np.zeros((self.R, n, n, 2)) if self.attacker_learns else None
        self._hold = np.zeros((self.R, n, n), dtype=bool) if self.attacker_learns else None
        self._form = INJECTION_FORMS[options.injection_form]

        self.rngs: list[np.random.Generator | None] = [None] * b
        self.state: sim.SimState | None = None
        self.last_info: sim.StepInfo | None = None  # the last step's, for analyses
        self._kind = np.zeros(b, dtype=np.int64)

    # ----------------------------------------------------------------------------------------
    # spaces

    def _build_spaces(self) -> None:
        s, n, e = self.S, self.N, self.E
        big = OBS_CLIP
        link_fields = [
            Field("fresh", 1, 0.0, 1.0, "1 if a packet was delivered on the link this step"),
            Field("chi2", 1, 0.0, big, "chi-square statistic sum_m (r_m / std_m)^2 this step"),
            Field("cusum", 1, 0.0, big, "CUSUM statistic g"),
            Field("weight", 1, 0.0, 1.0, "attention weight a_ij of the link"),
            Field("alarm_chi2", 1, 0.0, 1.0, "chi-square alarm this step"),
            Field("alarm_cusum", 1, 0.0, 1.0, "CUSUM alarm this step"),
            Field("alarm_attention", 1, 0.0, 1.0, "attention-weight alarm this step"),
        ]
        time_fields = [
            Field("time", 1, 0.0, 1.0, "k / T"),
            Field("active", 1, 0.0, 1.0, "1 if injections act at the next step (k dt >= start_s)"),
        ]
        att = [
            ("slot", s, [
                Field("sent", 2, -big, big, "true value x_j(k - tau) of the last packet delivered "
                      "on the slot (P, Q), before the injection"),
                Field("received", 2, -big, big, "what the receiver got on the slot (P, Q)"),
                Field("phi", 2, -big, big, "current injection phi / phi_max (P, Q)"),
                *link_fields,
                Field("valid", 1, 0.0, 1.0, "1 if the slot is a compromised link"),
            ]),
            ("global", 1, time_fields),
        ]
        if self.options.knowledge == "full":
            att += [
                ("node", n, [Field("x", 2, -big, big, "x_i of every DG (P, Q)"),
                             Field("activation", 2, 0.0, 1.0, "activation flags a^ac_i (P, Q)")]),
                ("reference", 1, [Field("ref", 2, -big, big, "SCADA reference (P, Q)")]),
            ]
        dfd = [
            ("node", n, [
                Field("x", 2, -big, big, "standardized increment x_i (P, Q)"),
                Field("spread", 2, 0.0, big, "max - min over x_i and the values DG i used for "
                      "its neighbours (P, Q)"),
                Field("activation", 2, 0.0, 1.0, "activation flags a^ac_i (P, Q); 0 = saturated"),
            ]),
            ("global", 1, [
                Field("ref", 2, -big, big, "SCADA reference Delta x^ref (P, Q)"),
                Field("freq", 1, -big, big, "frequency deviation / freq_scale_hz"),
            ]),
            ("link", e, link_fields),
            ("time", 1, time_fields),
        ]
        self.layouts: dict[str, list[Group]] = {}
        self.observation_spaces: dict[str, spaces.Box] = {}
        self.action_spaces: dict[str, spaces.Box] = {}
        self._bounds: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._index: dict[str, dict[str, np.ndarray]] = {}
        for role, spec in (("attacker", att), ("defender", dfd)):
            groups, low, high, index = _build_layout(spec)
            low32, high32 = low.astype(np.float32), high.astype(np.float32)
            self.layouts[role] = groups
            self.observation_spaces[role] = spaces.Box(low32, high32, low.shape, np.float32)
            self._bounds[role] = (low32.astype(np.float64), high32.astype(np.float64))
            self._index[role] = index
        for role, dim in (("attacker", self.att_dim), ("defender", self.def_dim)):
            self.action_spaces[role] = spaces.Box(-1.0, 1.0, (max(dim, 1),), np.float32)

    def obs_indices(self, role: str) -> dict[str, np.ndarray]:
        """{feature name: indices into ``role``'s observation}: (count, width) for per-item
        features (width-1 features (count,)), (width,) or a scalar for global ones. E.g.
        ``obs[..., core.obs_indices("attacker")["phi"]]`` is (..., S, 2)."""
        return dict(self._index[role])

    # ----------------------------------------------------------------------------------------
    # seeding and resets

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
        if self.state is None:  # nothing to keep yet: start every env
            mask = np.ones(self.B, dtype=bool)
        if mask.any():
            self._restart(mask, options)

    def _restart(self, mask: np.ndarray, options: Mapping[str, Any] | None) -> None:
        options = reset_options(options, RESET_OPTIONS)
        b = self.B
        if any(self.rngs[i] is None for i in np.flatnonzero(mask)):
            self.seed([None] * b)
        idx = np.flatnonzero(mask)
        rngs = [self.rngs[i] for i in idx]
        kinds = np.zeros(len(idx), dtype=np.int64)
        if self.suite is None and options.get("attack") is not None:
            raise ValueError("options['attack'] needs a scripted attacker (the attacker role is "
                             "learning, or attacks='none')")
        if self.suite is not None:
            if self.suite.k > 1:
                kinds = np.array([int(r.integers(self.suite.k)) for r in rngs], dtype=np.int64)
            forced = options.get("attack")
            if forced is not None:
                if forced not in self.suite.names:
                    raise ValueError(f"options['attack'] = {forced!r} is not one of the "
                                     f"suite's attacks {list(self.suite.names)}")
                kinds[:] = self.suite.names.index(forced)
        twins = [copy.deepcopy(r) for r in rngs] if self.twin else []
        full = self.state is None or mask.all()
        mask_r = np.concatenate([mask, mask]) if self.twin else mask
        if full:
            state = sim.reset(self.params, rngs + twins, attacked=self._attacked)
        else:
            state = sim.reset_members(self.params, self.state, mask_r, rngs + twins,
                                      attacked=self._attacked)
        self._kind = kinds if full else self._kind.copy()
        if not full:
            self._kind[idx] = kinds
        if self.suite is not None:
            kind_r = np.concatenate([self._kind, self._kind]) if self.twin else self._kind
            state = dataclasses.replace(state, attack=AttackSuite.with_kinds(state.attack, kind_r))
        self.state = state
        self.last_info = None
        self._reset_slots(mask, full)
        self._reset_source(mask, full)

    def _reset_slots(self, mask: np.ndarray, full: bool) -> None:
        b, n, s = self.B, self.N, self.S
        if self._fixed_slots is not None:
            recv, send, valid = (np.broadcast_to(a, (b, s)) for a in self._fixed_slots)
            valid = valid & self.state.compromised[:b][np.arange(b)[:, None], recv, send]
        else:
            per = self.cfg.fdi.per_node
            comp = self.state.compromised[:b]
            order = np.argsort(~comp, axis=2, kind="stable")[:, :, :per]  # (B, N, P)
            valid = np.take_along_axis(comp, order, axis=2).reshape(b, s)
            send = order.reshape(b, s)
            recv = np.broadcast_to(np.repeat(np.arange(n), per), (b, s))
        self.slot_recv, self.slot_send, self.slot_valid = recv, send, valid
        self._n_valid = np.maximum(valid.sum(axis=1), 1)
        held = self.state.held[:b].reshape(-1, 2)[np.arange(b)[:, None] * n * n + recv * n + send]
        if full:
            self._phi = np.zeros((b, s, 2))
            self._seen_true, self._seen_recv = held, held.copy()
        else:
            m = mask[:, None, None]
            self._phi = np.where(m, 0.0, self._phi)
            self._seen_true = np.where(m, held, self._seen_true)
            self._seen_recv = np.where(m, held, self._seen_recv)

    def _reset_source(self, mask: np.ndarray, full: bool) -> None:
        b, n = self.B, self.N
        st = self.state
        zeros_b = np.zeros((b, n, n), dtype=bool)
        fresh = _Source(
            fresh=zeros_b, delivered=st.held[:b], used=st.held[:b],
            residual=np.zeros((b, n, n, 2)),
            weights=att.attention_weights(st.attention.scores[:b], self.adj),
            chi2=zeros_b, cusum=zeros_b, attention=zeros_b, any=zeros_b,
            phi=np.zeros((b, n, n, 2)),
        )
        zero_terms = self._zero_terms()
        if full:
            self._src = fresh
            self.terms = zero_terms
            return
        self._src = _Source(**{
            f.name: _where_rows(mask, getattr(fresh, f.name), getattr(self._src, f.name))
            for f in dataclasses.fields(_Source)})
        self.terms = {k: np.where(mask, 0.0, v) for k, v in self.terms.items()}

    def _zero_terms(self) -> dict[str, np.ndarray]:
        names = ["band", "tracking", "freq", "false_alarms"]
        if self.attacker_learns:
            names = ["damage", "own_alarms", "energy"] + names
        return {k: np.zeros(self.B) for k in names}

    # ----------------------------------------------------------------------------------------
    # stepping

    @property
    def first_attack_step(self) -> int:
        """The first step k whose injection acts (k dt >= fdi.start_s)."""
        return max(0, math.ceil((self.start_s - _T_EPS) / self.dt))

    def _check_attack_window(self) -> None:
        """A learning attacker needs at least one step at which its injections act."""
        if self.attacker_learns and self.first_attack_step >= self.T:
            raise ConfigError(
                f"fdi.start_s = {self.start_s:g} s is step {self.first_attack_step}, past the "
                f"episode's last step {self.T - 1} (episode_steps = {self.T}, dt = "
                f"{self.dt:g} s): the attacker would never act and its reward would always be 0. "
                f"Use episode_steps > {self.first_attack_step} or fdi.start_s <= "
                f"{(self.T - 1) * self.dt:g} s")

    def injection_active(self) -> np.ndarray:
        """(B,) bool: injections act at the next step (its t = k dt >= fdi.start_s)."""
        return self.state.k[: self.B] * self.dt + _T_EPS >= self.start_s

    def step(
        self, attacker_action: Any = None, defender_action: Any = None
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Advance every env one step. Returns (rewards {role: (B,)}, terminated, truncated).

        Actions: numbers of shape ``action_shapes[role]`` ((B, dim), or (dim,) without
        ``batched_actions``) for the learning roles, else a TypeError or ValueError before
        anything is stepped (:func:`flat_action`); ignored for the others. NaN -> 0; +-inf and
        out-of-range values are clipped to [-1, 1].
        """
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        b, opt = self.B, self.options
        # both actions are checked before either kernel writes (the injection is in place)
        a_att = flat_action(attacker_action, self.action_shapes["attacker"],
                            self._action_what["attacker"]) if self.attacker_learns else None
        a_def = flat_action(defender_action, self.action_shapes["defender"],
                            self._action_what["defender"]) if self.defender_learns else None
        active = self.injection_active()
        injection = None
        if self.attacker_learns:
            injection = self._inj
            kernels.attacker_injection(
                a_att, active, self.slot_valid, self.slot_recv, self.slot_send, self._form,
                float(opt.phi_max), PHI_CAP, self._phi, injection, self._hold)
        sigma = None
        if self.defender_learns:
            sigma = kernels.defender_sigma(a_def, self._sigma_ref_flat, float(opt.sigma_max),
                                           self.R)
            if opt.sigma_per_node:
                sigma = sigma.reshape(self.R, self.N, 3)
        state, info = sim.step(self.params, self.state, injection=injection, sigma=sigma,
                               hold=self._hold if self._form == 2 else None)
        self.state = state
        self.last_info = info
        al = info.alarms
        src = self._src = _Source(
            fresh=info.fresh[:b], delivered=info.delivered[:b], used=info.used[:b],
            residual=info.residual[:b],
            weights=info.attention_weights[:b], chi2=al["chi2"][:b], cusum=al["cusum"][:b],
            attention=al["attention"][:b], any=al["any"][:b], phi=info.phi[:b],
        )
        if self.attacker_learns:
            kernels.update_seen(src.fresh, src.delivered, src.used, self.slot_recv,
                                self.slot_send, self._seen_true, self._seen_recv)
            if self._form == 2:  # phi: the false data on the slot's last delivered packet
                self._phi = np.where(self.slot_valid[:, :, None],
                                     self._seen_recv - self._seen_true, 0.0)
        rewards = self._rewards(active)
        return rewards, ~state.alive[:b], state.k[:b] >= self.T

    def _attack_on(self, active: np.ndarray) -> np.ndarray:
        if self.attacker_learns:
            return active
        if self.suite is None:
            return np.zeros(self.B, dtype=bool)
        return active & self.suite.is_attack[self._kind]

    def _rewards(self, active: np.ndarray) -> dict[str, np.ndarray]:
        """Rewards of the step just taken; the terms go to ``self.terms`` (see the spec).

        One kernel (:func:`rhpc_env.envs.kernels.rewards`): band and tracking are the one-step
        versions of :func:`rhpc_env.metrics.spread` (mean over P and Q; 0 with no active DG) and
        :func:`rhpc_env.metrics.reference_tracking_error` over the active DGs (a test checks
        they agree); every non-negative term is clipped to [0, TERM_CLIP] (NaN -> TERM_CLIP), and
        a failed power flow gives every physical term TERM_CLIP.
        """
        st, opt, learns = self.state, self.options, self.attacker_learns
        terms, rewards = kernels.rewards(
            st.x, st.act, st.ref, st.grid.freq_dev_hz, st.alive, st.compromised[: self.B],
            self._src.any, self._attack_on(active), learns, self._phi, self._n_valid,
            1.0 / opt.freq_scale_hz, 1.0 / opt.phi_max**2, TERM_CLIP, float(opt.lambda_alarm),
            float(opt.energy_cost), float(opt.false_alarm_cost))
        names = ("band", "tracking", "freq", "false_alarms")
        self.terms = dict(zip(names, terms[:4], strict=True))
        out = {"defender": rewards[0]}
        if learns:
            self.terms.update(damage=terms[4], own_alarms=terms[5], energy=terms[6])
            out["attacker"] = rewards[1]
        return out

    # ----------------------------------------------------------------------------------------
    # observations and info

    def observe(self, role: str) -> np.ndarray:
        """(B, dim) float32 observation of ``role`` for every env (a new array): the features
        of the spec, clipped to the observation space's bounds, NaN -> 0 (one kernel each,
        :mod:`rhpc_env.envs.kernels`)."""
        b, st, src, opt = self.B, self.state, self._src, self.options
        low, high = self._bounds[role]
        time = (st.k[:b], 1.0 / self.T, self.injection_active())
        links = (src.fresh, src.residual, self._inv_std, st.detectors.g[:b], src.weights,
                 src.chi2, src.cusum, src.attention)
        if role == "attacker":
            return kernels.observe_attacker(
                self._seen_true, self._seen_recv, self._phi, 1.0 / opt.phi_max, self.slot_recv,
                self.slot_send, self.slot_valid, *links, *time,
                self.layouts["attacker"][1].start, opt.knowledge == "full", st.x[:b],
                st.act[:b], st.ref[:b], low, high)
        return kernels.observe_defender(
            st.x[:b], st.act[:b], st.ref[:b], st.grid.freq_dev_hz[:b], 1.0 / opt.freq_scale_hz,
            src.used, self.adj, self.link_recv, self.link_send, *links, *time, low, high)

    def info(self, row: int | None = None, mode: str = "full") -> dict[str, Any]:
        """The batch info (every value an array with the env axis B first), or env ``row``'s
        (arrays of that env, scalars as Python bool / int / float / str); see the spec.

        Every array is new on each call or a view of arrays the sim made new on this step (the
        constant ones are copied), so info from different steps never shares memory. Under
        ``physics: dynamic`` "grid" also holds ``freq_hz``, ``delta_rad`` and
        ``current_limited`` (per GFM: frequency deviation, internal angle, current cap acting)
        and ``p_cmd_mw`` / ``q_cmd_mvar`` (per DG: the commands beside the measured outputs).

        ``mode`` (:data:`INFO_MODES`): "full" this nested dict; "flat" the same values one
        level deep (:meth:`flat_info`); "minimal" ``{}``.
        """
        if mode == "flat":
            return self.flat_info(row)
        if mode == "minimal":
            return {}
        st = self.state
        g = st.grid
        if row is None:
            r: Any = slice(0, self.B)

            def scalar(v: np.ndarray) -> Any:
                return v[r]
        else:
            r = int(row)

            def scalar(v: np.ndarray) -> Any:
                return v[r].item()

        info = {
            "grid": {
                "vm_pu": g.vm_pu[r], "va_degree": g.va_degree[r],
                "p_dg_mw": g.p_dg_mw[r], "q_dg_mvar": g.q_dg_mvar[r],
                "dg_bus": self._dg_bus[r].copy(),
                "p_load_mw": g.p_load_mw[r], "q_load_mvar": g.q_load_mvar[r],
                "p_pcc_mw": scalar(g.p_pcc_mw), "q_pcc_mvar": scalar(g.q_pcc_mvar),
                "freq_dev_hz": scalar(g.freq_dev_hz), "converged": scalar(g.converged),
            },
            "x": st.x[r],
            "saturated": st.act[r] < 0.5,
            "alarms": self._src.any[r],
            "powerflow_converged": scalar(st.alive),
            "reward_terms": {k: scalar(v) for k, v in self.terms.items()},
            "k": scalar(st.k),
            "compromised": st.compromised[r].copy(),
            "phi": self._src.phi[r],
        }
        if st.dyn is not None:  # physics: dynamic
            info["grid"].update(
                freq_hz=st.dyn_out.freq_gfm_hz[r], delta_rad=st.dyn.delta_rad[r],
                p_cmd_mw=st.p_out[r], q_cmd_mvar=st.q_out[r],
                current_limited=st.dyn_out.current_limited[r])
        if self.suite is not None:
            names = self.suite.names
            info["attack"] = self.suite.names_array[self._kind] if row is None else \
                names[self._kind[r]]
        return info

    def flat_info(self, row: int | None = None) -> dict[str, Any]:
        """The info of :meth:`info` one level deep, with only numbers and numpy arrays.

        The nested dicts' entries become ``"<dict>.<key>"`` (``"grid.vm_pu"``,
        ``"reward_terms.band"``, in :data:`TERM_NAMES` order); the scripted attack's name
        becomes ``"attack_id"``, its index in ``core.suite.names``. An env's scalars are numpy
        scalars (``np.float64``, ``np.int64``, ``np.bool_``: every value has a ``dtype``, which
        TorchRL's info reader reads); the batch's values are arrays with the env axis first.
        The keys and their order are fixed at construction (the same at reset and at every
        step), which is what TorchRL's, skrl's and Tianshou's info readers need.
        """
        nested = self.info(row)
        out: dict[str, Any] = {}
        for key, value in nested.items():
            if key == "reward_terms":
                out.update((f"{key}.{k}", value[k]) for k in TERM_NAMES if k in value)
            elif isinstance(value, dict):
                out.update((f"{key}.{k}", v) for k, v in value.items())
            elif key == "attack":
                out["attack_id"] = self._kind.copy() if row is None else self._kind[row]
            else:
                out[key] = value
        if row is not None:
            for key, value in out.items():
                if not isinstance(value, np.ndarray):
                    out[key] = np.asarray(value)[()]  # Python bool / int / float -> numpy
        return out

    def render_row(self, row: int = 0) -> dict[str, Any]:
        """What the renderer records for env ``row`` at the current step."""
        st, src = self.state, self._src
        return {
            "t": float(st.k[row] * self.dt),
            "x": st.x[row].copy(),
            "p_dg_mw": st.grid.p_dg_mw[row].copy(),
            "q_dg_mvar": st.grid.q_dg_mvar[row].copy(),
            "weights": src.weights[row][self.link_recv, self.link_send],
            "alarms": src.any[row][self.link_recv, self.link_send],
            "compromised": st.compromised[row][self.link_recv, self.link_send],
        }

    def link_labels(self) -> list[str]:
        """'DGj->DGi' for every defender link l."""
        return [f"{self.names[j]}->{self.names[i]}"
                for i, j in zip(self.link_recv, self.link_send, strict=True)]

    def slot_labels(self, row: int = 0) -> list[str]:
        """'DGj->DGi' for every attacker slot of env ``row`` ('-' for an invalid slot)."""
        return [f"{self.names[j]}->{self.names[i]}" if v else "-" for i, j, v in zip(
            self.slot_recv[row], self.slot_send[row], self.slot_valid[row], strict=True)]


def row_info(info: dict[str, Any], row: int) -> dict[str, Any]:
    """One env's info from a batch info: arrays indexed at ``row``, scalars as Python types."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if isinstance(value, dict):
            out[key] = row_info(value, row)
        else:
            v = value[row]
            out[key] = v.item() if isinstance(v, np.generic) else v
    return out


def spec_table(core: RHPCCore, role: str) -> str:
    """A plain-text table of ``role``'s observation layout (groups, fields, bounds, meaning)."""
    lines = []
    for g in core.layouts[role]:
        items = f"{g.count} x {g.item_width}" if g.count > 1 else f"{g.item_width}"
        lines.append(f"[{g.start}, {g.stop}) {g.name}: {items} values")
        offset = 0
        for f in g.fields:
            at = f"+{offset}" if f.width == 1 else f"+{offset}..{offset + f.width - 1}"
            lines.append(f"    {at:<8} {f.name:<16} [{f.low:g}, {f.high:g}]  {f.meaning}")
            offset += f.width
    return "\n".join(lines)


__all__ = [
    "OBS_CLIP",
    "PHI_CAP",
    "RESET_OPTIONS",
    "INFO_MODES",
    "ROLES",
    "TERM_CLIP",
    "TERM_NAMES",
    "LINK_FIELDS",
    "EnvOptions",
    "Field",
    "Group",
    "RHPCCore",
    "COMPILE_NOTICE",
    "OPTION_FLOOR",
    "OPTION_LIMIT",
    "OPTION_RULES",
    "Rule",
    "action_to_sigma",
    "announce_compilation",
    "check_attacks",
    "check_links",
    "check_option",
    "cached_params",
    "check_info_mode",
    "flat_action",
    "reset_options",
    "resolve_config",
    "row_info",
    "sigma_to_action",
    "spec_table",
]
