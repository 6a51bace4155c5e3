"""Training as a library: the building blocks and the routines that ``train/`` runs.

The scripts in ``train/`` are thin command lines over this package (an ``Args`` dataclass and a
``main``); no script runs another one. One module per stage:

=====================  =========================================================================
module                 owns
=====================  =========================================================================
``args``               arguments: defaults from the packaged YAML (:func:`yaml_defaults`), the
                       command line (:func:`parse_args`), the shared rules (:data:`SEED` ...)
                       and the rules across fields (:func:`check_rollout` ...)
``writes``             the run's files written atomically (:mod:`rhpc_env.atomic`), a failure a
                       :class:`WriteError` naming the file
``interrupts``         Ctrl-C and SIGTERM: a checkpoint, then one line (:func:`run_script`,
                       :class:`StopOnSignal`, :class:`Interrupted`)
``runs``               run folders: naming, markers, locks, ``--resume`` / ``--overwrite``
``checkpoints``        :class:`AtomicCheckpoint`, :func:`load_newest`, :class:`ProgressBar`
``models``             model arguments found and dry-checked before any work
``best_response``      the attacker's best response (``train/adversary.py``; the defender's
                       rounds and the exploitability runs call it with typed arguments)
``population``         the defender against a population of attackers: its opponents, the
                       meta-strategy, the selection of the run's defender
``rounds``             the defender's rounds (PSRO) on disk: phases, interrupts, resume, report
                       (``train/defender.py``)
``exploitability``     exploitability's arguments and the ranking of the defenders, its reports
                       (``train/exploit.py``)
``exploit_runs``       a fresh best response per defender and seed, evaluated on held-out seeds
``matrix``             the robustness matrix, every defender against every attacker
                       (``train/evaluate.py``)
=====================  =========================================================================

This ``__init__`` re-exports the building blocks (the names of the former
``rhpc_env.lab.training`` module); the routines are imported from their modules.
"""

from rhpc_env.atomic import NotWritableError
from rhpc_env.config.fields import Rule
from rhpc_env.lab.training.args import (
    EVAL_SEEDS,
    MAX_NUM_ENVS,
    MAX_ROLLOUT,
    SCALE,
    SEED,
    THREADS,
    WEIGHT,
    check_choices,
    check_fields,
    check_layers,
    check_rollout,
    check_seed_span,
    env_mode,
    explicit_flags,
    fail,
    flag,
    integer,
    make_env_options,
    parse_args,
    yaml_defaults,
)
from rhpc_env.lab.training.checkpoints import (
    AtomicCheckpoint,
    ProgressBar,
    checkpoints,
    load_newest,
    note_unreadable,
    planned_timesteps,
)
from rhpc_env.lab.training.interrupts import Interrupted, StopOnSignal, run_script
from rhpc_env.lab.training.models import check_model, resolve_models
from rhpc_env.lab.training.runs import (
    RUN_FLAGS,
    RUN_LOCK,
    RUN_MARKER,
    RUN_NAME,
    FolderLock,
    Run,
    RunError,
    begin_run,
    check_run_folder,
    claim_run,
    default_run_name,
    holds_files,
    latest_run,
    model_file,
    open_run,
    read_run_args,
    resumed_args,
    run_owner,
)
from rhpc_env.lab.training.writes import (
    WriteError,
    atomic_save_model,
    atomic_save_normalization,
    atomic_write_bytes,
    atomic_write_json,
    vecnormalize_path,
    writing,
)

__all__ = [
    "EVAL_SEEDS", "MAX_NUM_ENVS", "MAX_ROLLOUT", "RUN_FLAGS", "RUN_LOCK", "RUN_MARKER",
    "RUN_NAME", "SCALE", "SEED", "THREADS", "WEIGHT", "AtomicCheckpoint", "FolderLock",
    "Interrupted", "NotWritableError", "ProgressBar", "Rule", "Run", "RunError",
    "StopOnSignal", "WriteError", "atomic_save_model", "atomic_save_normalization",
    "atomic_write_bytes", "atomic_write_json", "begin_run", "check_choices", "check_fields",
    "check_layers", "check_model", "check_rollout", "check_run_folder",
    "check_seed_span", "checkpoints", "claim_run", "default_run_name", "env_mode",
    "explicit_flags", "fail", "flag", "holds_files", "integer", "latest_run", "load_newest",
    "make_env_options", "model_file", "note_unreadable", "open_run", "parse_args",
    "planned_timesteps", "read_run_args", "resolve_models", "resumed_args", "run_owner",
    "run_script", "vecnormalize_path", "writing", "yaml_defaults",
]
