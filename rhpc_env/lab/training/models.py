"""Trained models given as arguments: found (a ``.zip``, a run folder or a root of run
folders) and dry-checked before any work.

:func:`resolve_models` turns each model argument into the path of its ``.zip`` and refuses one
of the other role; :func:`check_model` loads it as the training or the evaluation will (SB3
loads it, its sidecar files lie beside it, it was trained as its role in spaces of the size
that role has in every scenario it will play).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from pathlib import Path

from rhpc_env.config import ConfigError
from rhpc_env.envs.core import EnvOptions
from rhpc_env.lab.evaluation import (
    Matchup,
    check_model_fits,
    matchup_core,
    model_sidecars,
    saved_options,
)
from rhpc_env.lab.training.runs import RunError, model_file
from rhpc_env.policies.loader import load_sb3_policy

MODEL_FILES = {"attacker": ("model.zip", "attacker.zip"), "defender": ("defender.zip",)}
"""The model a run folder holds for each role."""


def resolve_models(models: Mapping[str, str], role: str, what: str) -> dict[str, str]:
    """label -> the ``.zip`` each model of ``models`` names (a run folder or a root of run
    folders resolved: :func:`~rhpc_env.lab.training.runs.model_file`); a :class:`ConfigError`
    naming ``what`` (the flag) for a missing model or one trained as the other role."""
    files = MODEL_FILES[role]
    paths = {}
    for label, given in models.items():
        try:
            path = model_file(Path(given), files)
        except RunError as err:
            raise ConfigError(f"{what}: {label!r}: {err}") from None
        if path is None:
            raise ConfigError(f"{what}: {label!r}: no model at {given!r} (an SB3 .zip, a run "
                              f"folder with {' or '.join(files)}, or their root)")
        trained_as = saved_options(path).get("role")
        if trained_as not in (None, role):
            raise ConfigError(f"{what}: {label!r}: {path} is a trained {trained_as} model, not "
                              f"{'an' if role == 'attacker' else 'a'} {role}")
        paths[label] = str(path)
    return paths


def check_model(path: Path, role: str, modes: Collection[str], options: EnvOptions, what: str,
                episode_steps: int | None = None) -> None:
    """A :class:`ConfigError` naming ``what`` (its flag and label) unless the trained model
    ``path`` can play ``role`` in each scenario of ``modes``: SB3 loads it, the files it needs
    lie beside it (:func:`rhpc_env.lab.evaluation.model_sidecars`: its env options and observation
    statistics) and it was trained as ``role`` in spaces of the size that role has there
    (:func:`rhpc_env.lab.evaluation.check_model_fits`; ``options``: the other role's env options,
    ``episode_steps`` the episodes'). A dry run of what the training or evaluation will load,
    made before any work."""
    try:
        policy = load_sb3_policy(path)
    except Exception as err:  # what zipfile, SB3 or torch raise for a file that is no model
        raise ConfigError(f"{what}: {path} is not an SB3 model that loads "
                          f"({type(err).__name__}: {err})".replace("\n", " ")) from None
    try:
        missing = [p.name for p in model_sidecars(path) if not p.is_file()]
    except ValueError as err:  # an env options file that is no JSON
        raise ConfigError(f"{what}: the env options beside {path} do not read ({err})") from None
    if missing:
        raise ConfigError(f"{what}: {path} has no {' or '.join(missing)} beside it (the training "
                          f"scripts write them with the model: copy them along)")
    for mode in modes:
        matchup = Matchup(mode, "rhpc", "none", **{f"{role}_model": str(path)})
        core = matchup_core(matchup, 1, options, episode_steps)
        try:
            check_model_fits(policy, core, role, path)
        except ValueError as err:
            raise ConfigError(f"{what}: {err}") from None
