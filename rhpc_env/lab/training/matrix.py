"""The robustness matrix (``train/evaluate.py``): every defender against every attacker, in
every mode, on held-out seeds.

:func:`cells` lists the (mode, defender, attacker) cells, learned models included;
:func:`run_matrix` evaluates each (:func:`rhpc_env.lab.evaluation.evaluate`), writing the rows
so far after every cell and keeping the cells an earlier run computed with the same settings
(:func:`cell_settings`: the seeds, the episode length, the env options and a SHA-256 of the
model files); :func:`to_markdown`, :func:`to_csv` and :func:`heatmap` are ``matrix.md``,
``matrix.csv`` and ``matrix.png``; ``--exploit`` adds the exploitability of an
``exploit.json`` (:func:`load_exploit`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np

from rhpc_env.config import ConfigError
from rhpc_env.config.fields import Int, Str, ranged, refuse
from rhpc_env.cyber.attacks import list_attacks
from rhpc_env.envs.core import EnvOptions
from rhpc_env.lab.evaluation import (
    DEFENDERS,
    Matchup,
    evaluate,
    matchup_core,
    options_path,
    summarise,
)
from rhpc_env.lab.training.args import (
    SEED,
    check_choices,
    check_fields,
    flag,
    make_env_options,
    yaml_defaults,
)
from rhpc_env.lab.training.models import MODEL_FILES, check_model, resolve_models
from rhpc_env.lab.training.writes import atomic_write_bytes, atomic_write_json
from rhpc_env.policies.loader import normalizer_path

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

METRICS = ("defender_return", "damage", "alarm_rate")
"""The metrics of a cell (each with its mean, std, median and bootstrap 95 % interval)."""

COLUMNS = ["mode", "defender", "attacker",
           *(f"{m}_{stat}" for m in METRICS
             for stat in ("mean", "std", "median", "ci_lo", "ci_hi")),
           "collapsed_mean"]
EXPLOIT_COLUMNS = ["exploitability", "exploitability_ci_lo", "exploitability_ci_hi"]
"""Added to matrix.csv with ``--exploit`` (empty for the cells of other modes or defenders)."""


@dataclass(frozen=True)
@yaml_defaults("evaluate")
class MatrixArgs:
    """The matrix's arguments: defaults in ``configs/train/evaluate.yaml``, allowed values
    beside each field and in :func:`validate`."""

    modes: tuple[str, ...] = ranged()
    defenders: tuple[str, ...] = ranged()
    attackers: tuple[str, ...] = ranged()
    defender_models: dict[str, str] = ranged()
    attacker_models: dict[str, str] = ranged()
    seeds: int = ranged(rule=Int(1))
    seed_start: int = ranged(rule=SEED)
    episode_steps: int = ranged(rule=Int())
    out: str = ranged(rule=Str())
    phi_max: float = ranged()
    injection_form: str = ranged(rule=Str())
    exploit: str | None = ranged(rule=Str(optional=True))


def validate(args: MatrixArgs) -> None:
    """A :class:`ConfigError` naming the first argument outside its allowed values."""
    check_fields(args)
    check_choices("modes", args.modes, ("islanded", "grid_connected"))
    check_choices("defenders", args.defenders, DEFENDERS)
    check_choices("attackers", args.attackers, ("none", *list_attacks()))
    make_env_options(phi_max=args.phi_max, injection_form=args.injection_form,
                     episode_steps=args.episode_steps)
    if not args.out or Path(args.out).is_file():
        raise refuse("--out", "a folder", args.out)
    if args.exploit is not None:
        load_exploit(args)


def load_exploit(args: MatrixArgs) -> dict[str, dict[str, float]]:
    """defender label -> its exploitability in ``--exploit``'s ``exploit.json`` ({} without
    it): ``mean``, ``ci_lo``, ``ci_hi`` (best-response damage), ``complete`` and ``mode``; a
    :class:`ConfigError` for a file that is missing, unreadable or of a mode not in --modes."""
    if args.exploit is None:
        return {}
    path = Path(args.exploit)
    if path.is_dir():
        path = path / "exploit.json"
    try:
        rep = json.loads(path.read_text())
        mode = rep["mode"]
        table = {}
        for e in rep["defenders"]:
            pooled = e["pooled"]
            table[str(e["defender"])] = {
                "mean": _number(e["exploitability"]), "ci_lo": _number(pooled["damage_ci_lo"]),
                "ci_hi": _number(pooled["damage_ci_hi"]), "complete": bool(e["complete"]),
                "mode": mode}
    except FileNotFoundError:
        raise ConfigError(f"--exploit: no such file {path} (an exploit.json of "
                          f"train/exploit.py or its folder)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"--exploit: {path} is not an exploit.json of train/exploit.py "
                          f"({type(err).__name__}: {err})") from None
    if mode not in args.modes:
        raise ConfigError(f"--exploit: {path} covers the {mode} mode, which --modes "
                          f"{list(args.modes)} leaves out")
    return table


def _number(value: object) -> float:
    """A JSON number (null: NaN)."""
    if value is None:
        return float("nan")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"expected a number, got {value!r}")
    return float(value)


def env_options(args: MatrixArgs) -> EnvOptions:
    """The env options every cell shares (a model's recorded ones override its role's)."""
    return make_env_options(phi_max=args.phi_max, injection_form=args.injection_form)


def check_attack_start(args: MatrixArgs) -> None:
    """A :class:`ConfigError` naming ``--episode-steps`` and ``fdi.start_s`` when an episode
    ends before the attack of an attacked cell (any attacker but ``none``) starts."""
    attacked = [a for a in args.attackers if a != "none"]
    attacked += [f"learned:{k}" for k in args.attacker_models]
    if not attacked:
        return
    for mode in args.modes:
        core = matchup_core(Matchup(mode, "rhpc", "none"), 1, env_options(args),
                            args.episode_steps)
        if core.first_attack_step >= core.T:
            raise ConfigError(
                f"--episode-steps {args.episode_steps} ends before the attack starts in the "
                f"{mode} mode (fdi.start_s = {core.start_s:g} s, step {core.first_attack_step}"
                f"): the attackers {attacked} would never act; use --episode-steps > "
                f"{core.first_attack_step} or --attackers '[\"none\"]' and no "
                "--attacker-models")


def with_models_resolved(args: MatrixArgs) -> MatrixArgs:
    """``args`` with every model given as a path to its ``.zip`` (a run folder or a root of run
    folders resolved); a :class:`ConfigError` for a missing model or one of the other role."""
    return dataclasses.replace(args, **{
        f"{role}_models": resolve_models(getattr(args, f"{role}_models"), role,
                                         flag(f"{role}_models"))
        for role in MODEL_FILES})


def check_models(args: MatrixArgs) -> None:
    """:func:`rhpc_env.lab.training.models.check_model` on every model of ``--attacker-models``
    and ``--defender-models``, in every mode of the matrix: SB3 loads it without an env, its
    sidecar files lie beside it, and it plays its role in spaces of the size the cells give
    it."""
    for role in MODEL_FILES:
        name = f"{role}_models"
        for label, path in getattr(args, name).items():
            check_model(Path(path), role, args.modes, env_options(args),
                        f"{flag(name)}: {label!r}", args.episode_steps)


def cells(args: MatrixArgs) -> list[Matchup]:
    """Every (mode, defender, attacker) cell, learned models included."""
    out = []
    defenders = [(d, None) for d in args.defenders]
    defenders += [(f"rhpc-tuned:{k}", v) for k, v in args.defender_models.items()]
    attackers = [(a, None) for a in args.attackers]
    attackers += [(f"learned:{k}", v) for k, v in args.attacker_models.items()]
    for mode in args.modes:
        for d, d_model in defenders:
            for a, a_model in attackers:
                out.append(Matchup(mode, "rhpc-tuned" if d_model else d, a, d_model, a_model))
    return out


def label(m: Matchup, args: MatrixArgs) -> tuple[str, str]:
    names = {v: k for k, v in args.defender_models.items()}
    anames = {v: k for k, v in args.attacker_models.items()}
    d = f"rhpc-tuned:{names[m.defender_model]}" if m.defender_model else m.defender
    a = f"learned:{anames[m.attacker_model]}" if m.attacker_model else m.attacker
    return d, a


def model_digest(path: str | None) -> str | None:
    """SHA-256 of a model's zip and the sidecar files beside it (None without a model)."""
    if path is None:
        return None
    digest = hashlib.sha256()
    for file in (Path(path), options_path(path), normalizer_path(path)):
        if file.is_file():
            digest.update(file.name.encode() + b"\0" + file.read_bytes())
    return digest.hexdigest()


def cell_settings(m: Matchup, args: MatrixArgs) -> dict:
    """What a cell's numbers depend on besides the code: its seeds, the episode length, the
    env options and its models' files."""
    return {"seed_start": args.seed_start, "seeds": args.seeds,
            "episode_steps": args.episode_steps, "phi_max": args.phi_max,
            "injection_form": args.injection_form,
            "defender_model": model_digest(m.defender_model),
            "attacker_model": model_digest(m.attacker_model)}


def kept_cells(path: Path) -> dict[tuple[str, str, str], dict]:
    """(mode, defender, attacker) -> ``{"settings", "row"}`` of the cells an earlier run wrote
    to ``matrix.json`` ({} when there is none or it does not read, which is said)."""
    if not path.is_file():
        return {}
    try:
        entries = json.loads(path.read_text())["cells"]
        return {(e["row"]["mode"], e["row"]["defender"], e["row"]["attacker"]):
                {"settings": e["settings"], "row": e["row"]} for e in entries}
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"{path} does not read ({type(err).__name__}: {err}): every cell runs",
              flush=True)
        return {}


def write_partial(out: Path, done: list[dict], exploit: dict[str, dict]) -> None:
    """The cells done so far to ``matrix.json`` (rows and settings) and ``matrix.csv``."""
    rows = with_exploitability([e["row"] for e in done], exploit)
    atomic_write_json(out / "matrix.json", {"cells": done})
    atomic_write_bytes(out / "matrix.csv", to_csv(rows, exploit=bool(exploit)).encode())


def run_matrix(args: MatrixArgs, exploit: dict[str, dict]) -> list[dict]:
    """Every cell's row, in :func:`cells` order, the rows so far written after each cell
    (:func:`write_partial`); a cell that ``matrix.json`` holds with the same settings is kept
    from it, not run again."""
    out = Path(args.out)
    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    opts = env_options(args)
    kept = kept_cells(out / "matrix.json")
    done: list[dict] = []
    for m in cells(args):
        start = time.perf_counter()
        d, a = label(m, args)
        settings = cell_settings(m, args)
        old = kept.get((m.mode, d, a))
        if old is not None and old["settings"] == settings:
            row, took = old["row"], "kept from matrix.json"
        else:
            s = summarise(evaluate(m, seeds, opts, episode_steps=args.episode_steps))
            row = {"mode": m.mode, "defender": d, "attacker": a, **s}
            took = f"{time.perf_counter() - start:.1f} s"
        done.append({"settings": settings, "row": row})
        write_partial(out, done, exploit)
        print(f"{m.mode:15s} {d:22s} {a:18s} reward {row['defender_return_mean']:9.2f} "
              f"damage {row['damage_mean']:.4f} alarms {row['alarm_rate_mean']:.4f} "
              f"({took})", flush=True)
    return [e["row"] for e in done]


def with_exploitability(rows: list[dict], exploit: dict[str, dict]) -> list[dict]:
    """``rows`` with the :data:`EXPLOIT_COLUMNS` of their (mode, defender), where ``exploit``
    covers it (None elsewhere)."""
    out = []
    for r in rows:
        e = exploit.get(r["defender"])
        covered = e is not None and e["mode"] == r["mode"]
        keys = ("mean", "ci_lo", "ci_hi")
        out.append({**r, **{c: e[k] if covered else None
                            for c, k in zip(EXPLOIT_COLUMNS, keys, strict=True)}})
    return out


def to_csv(rows: list[dict], exploit: bool = False) -> str:
    buf = io.StringIO()
    fields = COLUMNS + EXPLOIT_COLUMNS if exploit else COLUMNS
    writer = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


DIGITS = {"defender_return": 1, "damage": 4, "alarm_rate": 3}


def interval(mean: float, lo: float, hi: float, digits: int) -> str:
    """``mean [lo, hi]``, e.g. ``-93.6 [-94.0, -93.2]``."""
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def cell_text(r: dict) -> str:
    """A matrix cell: each metric's mean [bootstrap 95 % interval] and median."""
    parts = []
    for m, name in zip(METRICS, ("", "dmg ", "al "), strict=True):
        d = DIGITS[m]
        parts.append(f"{name}{interval(r[f'{m}_mean'], r[f'{m}_ci_lo'], r[f'{m}_ci_hi'], d)} "
                     f"(med {r[f'{m}_median']:.{d}f})")
    return "<br>".join(parts)


def exploit_text(e: dict | None) -> str:
    if e is None:
        return "n/a"
    text = interval(e["mean"], e["ci_lo"], e["ci_hi"], DIGITS["damage"])
    return text if e["complete"] else f"{text} (partial)"


def to_markdown(rows: list[dict], args: MatrixArgs, exploit: dict[str, dict] | None = None) -> str:
    exploit = exploit or {}
    lines = [f"# Robustness matrix ({args.seeds} held-out seeds per cell, "
             f"{args.episode_steps} steps per episode)", "",
             "Each cell: the defender's episodic reward (higher is better), then dmg, the damage "
             "(mean |x - x_twin| per step), and al, the alarm rate (alarms per compromised "
             "link-step while injections act); each as its mean over seeds [bootstrap 95 % "
             "interval of the mean] (med: the median over seeds).", ""]
    if exploit:
        lines += [f"exploitability: the damage of a best-response attacker trained against the "
                  f"defender (train/exploit.py, {args.exploit}): the mean over its training "
                  "seeds [bootstrap 95 % interval over (seed, episode) pairs]; n/a: not "
                  "covered.", ""]
    for mode in args.modes:
        sub = [r for r in rows if r["mode"] == mode]
        attackers = list(dict.fromkeys(r["attacker"] for r in sub))
        defenders = list(dict.fromkeys(r["defender"] for r in sub))
        extra = any(e["mode"] == mode for e in exploit.values())
        head = attackers + ["exploitability"] if extra else attackers
        lines += [f"## {mode}", "", "| defender | " + " | ".join(head) + " |",
                  "|---|" + "---|" * len(head)]
        for d in defenders:
            cell = {r["attacker"]: r for r in sub if r["defender"] == d}
            texts = [cell_text(cell[a]) for a in attackers]
            if extra:
                e = exploit.get(d)
                texts.append(exploit_text(e if e is not None and e["mode"] == mode else None))
            lines.append(f"| {d} | " + " | ".join(texts) + " |")
        lines.append("")
    return "\n".join(lines)


def heatmap(rows: list[dict], args: MatrixArgs) -> bytes:
    fig, axes = plt.subplots(1, len(args.modes), figsize=(6.5 * len(args.modes), 4.5),
                             squeeze=False)
    for ax, mode in zip(axes[0], args.modes, strict=True):
        sub = [r for r in rows if r["mode"] == mode]
        attackers = list(dict.fromkeys(r["attacker"] for r in sub))
        defenders = list(dict.fromkeys(r["defender"] for r in sub))
        grid = np.array([[next(r["defender_return_mean"] for r in sub
                               if r["defender"] == d and r["attacker"] == a)
                          for a in attackers] for d in defenders])
        im = ax.imshow(grid, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(attackers)), attackers, rotation=40, ha="right")
        ax.set_yticks(range(len(defenders)), defenders)
        for (i, j), v in np.ndenumerate(grid):
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", color="w", fontsize=8)
        ax.set_title(f"{mode}: defender episodic reward")
        fig.colorbar(im, ax=ax)
    fig.subplots_adjust(wspace=0.55)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
