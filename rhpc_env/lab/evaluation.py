"""Robustness evaluation: a defender against an attacker, both acting through the action spaces.

:func:`evaluate` runs one (defender, attacker) pair on a batch of seeds with the batched core
(:class:`rhpc_env.envs.core.RHPCCore`, both roles external, the attack-free twin on), so that
every attacker — none, a scripted attack (:class:`rhpc_env.policies.ScriptedAttackPolicy`) or a
trained model — is scored by the same damage and the same detectors, and every defender —
the paper's fixed sigma, an RL-tuned sigma, or another protocol — by the same reward.

Per seed (one episode each) it reports:

* ``defender_return``: the sum of the defender's reward over the episode;
* ``attacker_return``: the sum of the attacker's reward (damage - alarm penalty - energy);
* ``damage``: the mean per step of the damage term, mean |x - x_twin| over DGs and P, Q;
* ``alarm_rate``: alarms on compromised links per compromised link-step while injections act
  (``fdi.start_s`` on), the share of the attack's packets that a detector flags;
* ``time_to_detect_s``: from ``fdi.start_s`` to the first alarm on a compromised link (NaN if
  never);
* ``collapsed``: the episode ended in a power-flow failure.

With ``alarm_counts``, also each episode's ``own_alarms`` (alarms on compromised links while
injections act) and ``false_alarms`` (every other alarm).

A *defender* is a name from :data:`DEFENDERS` (a protocol variant with the reference sigma) or
``rhpc-tuned`` with a trained defender model; an *attacker* is ``none``, a scripted attack name
from ``configs/attacks`` or a trained attacker model (a path to an SB3 ``.zip``). Either role
may instead be played by a policy callable, observations (B, dim) -> actions (B, dim) (a
trained RLlib module, :func:`rhpc_env.lab.rllib.deterministic_policy`, in self-play's final
evaluation), scored by the same metrics.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rhpc_env.atomic import atomic_write_json
from rhpc_env.config import ScenarioConfig, load_config
from rhpc_env.envs.core import EnvOptions, RHPCCore
from rhpc_env.policies import NoAttack, ReferenceDefender, ScriptedAttackPolicy, load_sb3_policy
from rhpc_env.policies.loader import normalizer_path

# name -> changes to the scenario's control section (protocol, attention on/off)
DEFENDERS: dict[str, dict[str, Any]] = {
    "rhpc": {},
    "rhpc-no-attention": {"attention_enabled": False},
    "traditional": {"protocol": "traditional"},
    "wmsr": {"protocol": "wmsr"},
    "median": {"protocol": "median"},
}

Policy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Matchup:
    """One evaluation cell: a defender, an attacker, a scenario, the env options."""

    mode: str
    defender: str
    attacker: str
    defender_model: str | None = None  # an SB3 .zip for "rhpc-tuned"
    attacker_model: str | None = None  # an SB3 .zip for a learned attacker


def defender_config(mode: str | ScenarioConfig, defender: str) -> ScenarioConfig:
    """The scenario with the defender's protocol variant applied."""
    cfg = mode if isinstance(mode, ScenarioConfig) else load_config(mode)
    if defender == "rhpc-tuned":
        return cfg
    if defender not in DEFENDERS:
        raise ValueError(f"unknown defender {defender!r}; known: {sorted(DEFENDERS)} or "
                         "'rhpc-tuned' with a model")
    change = DEFENDERS[defender]
    control = cfg.control
    if "protocol" in change:
        control = dataclasses.replace(control, protocol=change["protocol"])
    if "attention_enabled" in change:
        control = dataclasses.replace(control, attention=dataclasses.replace(
            control.attention, enabled=change["attention_enabled"]))
    return cfg.replace(control=control)


def _policy(core: RHPCCore, role: str, name: str, model: str | None) -> Policy:
    """The policy of a role: reference / none / scripted / trained SB3 model."""
    if model is not None:
        policy = load_sb3_policy(model, deterministic=True)
        check_model_fits(policy, core, role, model)
        return policy
    if role == "defender":
        return ReferenceDefender(core)
    if name == "none":
        return NoAttack(core)
    return ScriptedAttackPolicy(core, name)


def attacker_policy(core: RHPCCore, model_path: str) -> Policy:
    """A trained attacker's deterministic policy on ``core``, checked to fit its spaces."""
    return _policy(core, "attacker", "learned", model_path)


def options_path(model_path: str | Path) -> Path:
    """Where a trained model's env options live: ``<stem>.env.json`` beside the zip."""
    path = Path(model_path)
    return path.with_name(f"{path.stem}.env.json")


def save_options(model_path: str | Path, options: EnvOptions, role: str | None = None) -> None:
    """Record the env options a model was trained with (its observation and action spaces),
    when given, the role it plays, and whether its observation statistics
    (:func:`rhpc_env.policies.loader.normalizer_path`) lie beside it: save those first."""
    record = dataclasses.asdict(options)
    if role is not None:
        record["role"] = role
    record["obs_norm"] = normalizer_path(model_path).is_file()
    atomic_write_json(options_path(model_path), record)


def saved_options(model_path: str | Path) -> dict[str, Any]:
    """The recorded env options of a model ({} when it has none)."""
    path = options_path(model_path)
    return json.loads(path.read_text()) if path.is_file() else {}


def model_sidecars(model_path: str | Path) -> list[Path]:
    """The files beside a trained model's zip that it needs: its env options
    (:func:`options_path`) and, where they record it, its observation statistics (models
    saved before that record cannot tell and are not asked for them)."""
    sidecars = [options_path(model_path)]
    if saved_options(model_path).get("obs_norm", False):
        sidecars.append(normalizer_path(model_path))
    return sidecars


def _describe(role: str | None, options: dict[str, Any]) -> str:
    if role == "attacker":
        return f"attacker, knowledge={options.get('knowledge', 'links')}"
    if role == "defender":
        return f"defender, sigma_per_node={options.get('sigma_per_node', False)}"
    return "role not recorded"


def check_model_fits(policy: Any, core: RHPCCore, role: str, model_path: str | Path) -> None:
    """Raise a ValueError, naming both sides, when a trained model does not fit ``role``'s
    spaces in ``core``: another role, or observations or actions of another size."""
    saved = saved_options(model_path)
    trained_as = saved.get("role")
    if trained_as is not None and trained_as != role:
        raise ValueError(f"{model_path} is a trained {trained_as} model; it cannot play the "
                         f"{role}")
    env_opts = dataclasses.asdict(core.options)
    for what, ours, theirs in (
            ("an observation", policy.observation_space, core.observation_spaces[role]),
            ("an action", policy.action_space, core.action_spaces[role])):
        if ours.shape != theirs.shape:
            raise ValueError(
                f"{model_path}: this model expects {what} of {int(np.prod(ours.shape))} values "
                f"({_describe(trained_as, saved)}); this env gives "
                f"{int(np.prod(theirs.shape))} ({_describe(role, env_opts)})")


def model_options(options: EnvOptions, *model_paths: str | None) -> EnvOptions:
    """``options`` updated with the recorded env options of the given models (attacker's
    options for its role, the defender's for its): a model acts in the spaces it learned."""
    keys = {"attacker": ("phi_max", "injection_form", "knowledge", "lambda_alarm", "energy_cost"),
            "defender": ("sigma_max", "sigma_per_node", "false_alarm_cost")}
    changes: dict[str, Any] = {}
    for role, path in zip(("attacker", "defender"), model_paths, strict=True):
        if path is not None:
            saved = saved_options(path)
            changes.update({k: saved[k] for k in keys[role] if k in saved})
    return dataclasses.replace(options, **changes)


def matchup_core(
    matchup: Matchup,
    num_envs: int,
    options: EnvOptions | None = None,
    episode_steps: int | None = None,
) -> RHPCCore:
    """The batched core :func:`evaluate` runs ``matchup`` on: both roles external, the twin on,
    each model's recorded env options for its role; a ConfigError for an attacker that would
    never act (``fdi.start_s`` past the episode's last step)."""
    cfg = defender_config(matchup.mode, matchup.defender)
    if episode_steps is not None:
        cfg = cfg.replace(episode_steps=int(episode_steps))
    opts = model_options(options or EnvOptions(), matchup.attacker_model, matchup.defender_model)
    opts = dataclasses.replace(opts, twin=True)
    # the attacker slot plays every attacker, "none" included: only a real one needs a step
    return RHPCCore(cfg, num_envs, learners=("attacker", "defender"), options=opts,
                    attack_window=matchup.attacker != "none")


def matchup_policies(core: RHPCCore, matchup: Matchup, attacker: bool = True,
                     defender: bool = True) -> tuple[Policy | None, Policy | None]:
    """(attacker, defender) of ``matchup`` on ``core``, each trained model loaded and checked
    to fit its role's spaces (:func:`check_model_fits`); None for a role left out."""
    return (_policy(core, "attacker", matchup.attacker, matchup.attacker_model)
            if attacker else None,
            _policy(core, "defender", matchup.defender, matchup.defender_model)
            if defender else None)


def evaluate(
    matchup: Matchup,
    seeds: Sequence[int],
    options: EnvOptions | None = None,
    episode_steps: int | None = None,
    *,
    attacker: Policy | None = None,
    defender: Policy | None = None,
    alarm_counts: bool = False,
) -> dict[str, np.ndarray]:
    """Run ``matchup`` once per seed (one batch) and return the per-seed metrics (module doc).

    A trained model's recorded env options (:func:`save_options`) override ``options`` for its
    role, so that it sees the observations and acts in the action space it was trained on.

    ``attacker``, ``defender``: a policy callable (observations (B, dim) -> actions (B, dim),
    such as a trained RLlib module's deterministic policy) that plays the role instead of the
    matchup's named policy or model; the matchup's names still choose the defender's protocol
    variant and whether the attack needs a step to act (not for ``"none"``). ``alarm_counts``:
    also each episode's alarm counts, ``own_alarms`` (on compromised links while injections act,
    ``alarm_rate``'s numerator) and ``false_alarms`` (every other alarm).
    """
    core = matchup_core(matchup, len(seeds), options, episode_steps)
    named = matchup_policies(core, matchup, attacker is None, defender is None)
    attacker = named[0] if attacker is None else attacker
    defender = named[1] if defender is None else defender
    for policy in (attacker, defender):
        if hasattr(policy, "reset"):
            policy.reset()
    core.seed(list(seeds))
    core.reset()
    b = core.B
    returns = {"defender": np.zeros(b), "attacker": np.zeros(b)}
    damage = np.zeros(b)
    own_alarms = np.zeros(b)
    false_alarms = np.zeros(b)
    link_steps = np.zeros(b)
    first_alarm = np.full(b, np.nan)
    alive = np.ones(b, dtype=bool)
    steps = np.zeros(b)
    n_links = core.state.compromised[:b].sum(axis=(1, 2))
    for _ in range(core.T):
        a_att = attacker(core.observe("attacker"))
        a_def = defender(core.observe("defender"))
        active = core.injection_active()
        rewards, terminated, _ = core.step(attacker_action=a_att, defender_action=a_def)
        live = alive.astype(float)
        for role in returns:
            returns[role] += live * rewards[role]
        terms = core.terms
        damage += live * terms["damage"]
        steps += live
        counted = alive & active
        own_alarms += np.where(counted, terms["own_alarms"], 0.0)
        false_alarms += live * terms["false_alarms"]
        link_steps += np.where(counted, n_links, 0.0)
        t = (core.state.k[:b] - 1) * core.dt
        hit = counted & (terms["own_alarms"] > 0) & np.isnan(first_alarm)
        first_alarm = np.where(hit, t - core.start_s, first_alarm)
        alive &= ~terminated
    with np.errstate(invalid="ignore", divide="ignore"):
        alarm_rate = np.where(link_steps > 0, own_alarms / link_steps, np.nan)
    out = {
        "defender_return": returns["defender"],
        "attacker_return": returns["attacker"],
        "damage": damage / np.maximum(steps, 1),
        "alarm_rate": alarm_rate,
        "time_to_detect_s": first_alarm,
        "collapsed": ~alive,
    }
    if alarm_counts:
        out.update(own_alarms=own_alarms, false_alarms=false_alarms)
    return out


def summarise(result: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean, standard deviation, median and the bootstrap 95 % interval of the mean
    (:func:`bootstrap_ci`, seed 0: the same numbers on every call) over seeds of every metric
    (NaN ignored): ``{key}_mean``, ``_std``, ``_median``, ``_ci_lo``, ``_ci_hi``."""
    out: dict[str, float] = {}
    for key, values in result.items():
        v = np.asarray(values, dtype=float)
        finite = v[np.isfinite(v)]
        some = finite.size > 0
        out[f"{key}_mean"] = float(finite.mean()) if some else float("nan")
        out[f"{key}_std"] = float(finite.std()) if some else float("nan")
        out[f"{key}_median"] = float(np.median(finite)) if some else float("nan")
        out[f"{key}_ci_lo"], out[f"{key}_ci_hi"] = bootstrap_ci(finite)
    return out


# --------------------------------------------------------------------------------------------
# Statistics over seeds

_BOOTSTRAP_CHUNK = 4_000_000
"""Most resampled values drawn at once (32 MB of indices): long inputs go in chunks."""


def _finite(values: Any) -> np.ndarray:
    v = np.asarray(values, dtype=float).ravel()
    return v[np.isfinite(v)]


def bootstrap_ci(values: Any, confidence: float = 0.95, n_resamples: int = 10_000,
                 seed: int = 0) -> tuple[float, float]:
    """The percentile bootstrap ``confidence`` interval of the mean of ``values`` (NaN and inf
    ignored): ``n_resamples`` resamples with replacement, drawn from
    ``np.random.default_rng(seed)`` (never numpy's global state), so that a seed always gives
    the same interval. ``(nan, nan)`` when no value is finite; ``(x, x)`` when every finite
    value is ``x`` (one value included)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if int(n_resamples) < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples!r}")
    v = _finite(values)
    if v.size == 0:
        return float("nan"), float("nan")
    if v.min() == v.max():
        return float(v[0]), float(v[0])
    rng = np.random.default_rng(seed)
    n, total = v.size, int(n_resamples)
    rows = max(1, _BOOTSTRAP_CHUNK // n)
    means = np.concatenate([v[rng.integers(0, n, size=(min(rows, total - start), n))].mean(axis=1)
                            for start in range(0, total, rows)])
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def paired_difference_ci(a: Any, b: Any, confidence: float = 0.95, n_resamples: int = 10_000,
                         seed: int = 0) -> tuple[float, float]:
    """The bootstrap interval (:func:`bootstrap_ci`) of ``mean(a - b)`` over seeds paired by
    index: ``a[i]`` and ``b[i]`` are two defenders' (or attackers') metric on the same seed i;
    a pair with a NaN on either side is left out. An interval above 0 says that A scores higher
    than B on the same seeds, one below 0 lower; one across 0 does not tell them apart at this
    ``confidence``. Resampling pairs keeps what a seed shares (its load, noise, attack), so the
    interval is narrower than two independent ones whenever the seed explains much of the
    spread."""
    x = np.asarray(a, dtype=float).ravel()
    y = np.asarray(b, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"paired values need the same number of seeds, got {x.size} and "
                         f"{y.size}")
    return bootstrap_ci(x - y, confidence, n_resamples, seed)
