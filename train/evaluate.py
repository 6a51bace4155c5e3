"""The robustness matrix: every defender against every attacker, in both modes.

    python train/evaluate.py                                   # configs/train/evaluate.yaml
    python train/evaluate.py --attacker-models '{"ppo": "runs/adversary"}'
    python train/evaluate.py --defender-models '{"tuned": "runs/defender/NAME/defender.zip"}'
    python train/evaluate.py --exploit runs/exploit/exploit.json   # + an exploitability column

Defenders: RHPC with the paper's sigma, RHPC RL-tuned (when a model is given), RHPC without
attention, traditional, W-MSR, median. Attackers: none, each scripted attack of configs/attacks
(through the attacker's action space), each learned model given. For each cell, over ``--seeds``
held-out seeds on the batched env (``rhpc_env.lab.evaluation.evaluate``): the defender's episodic
reward, the damage against the attack-free twin and the alarm rate, each as its mean with the
bootstrap 95 % interval of the mean (``rhpc_env.lab.evaluation.bootstrap_ci``) and its median.
``--exploit`` (an ``exploit.json`` of ``train/exploit.py``) adds an exploitability column to its
mode's table: the damage of a best-response attacker trained against each defender it covers
(matched by label: ``rhpc``, ``wmsr``, ..., ``rhpc-tuned:<label>``). Writes ``matrix.md``,
``matrix.csv``, ``matrix.json`` and ``matrix.png`` (a heatmap of the defender's mean episodic
reward) under ``--out``, atomically.

Partial results are kept: after every cell the rows so far are written to ``matrix.csv`` and
``matrix.json`` (which also records each cell's settings: the seeds, ``--episode-steps``, the env
options and a SHA-256 of its model files), so a cell that fails or an interrupted run loses
nothing computed before it. Run the same command again with the same ``--out`` and every cell
that ``matrix.json`` holds with the same settings is kept, not run again (delete it to recompute
them, e.g. after changing the code); ``matrix.md`` and ``matrix.png`` follow when every cell is
done.

A model is an SB3 ``.zip``, a run folder of ``train/adversary.py`` or ``train/defender.py`` (its
``model.zip``, ``attacker.zip`` or ``defender.zip``) or the root of run folders (the run its
``latest.json`` names). Before the first cell runs, every argument (``validate``), the
attack start against ``--episode-steps`` (``check_attack_start``), every model
(``check_model``: SB3 loads it without an env, its sidecar files are there, it plays the role
of the flag it was given in and fits that role's spaces in every mode) and ``--out`` (writable)
are checked; a refusal is an ``evaluate.py: error:`` line naming the flag, exit status 2.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.atomic import NotWritableError, check_writable_folder  # noqa: E402
from rhpc_env.config import ConfigError  # noqa: E402
from rhpc_env.lab.training import fail, parse_args  # noqa: E402
from rhpc_env.lab.training.matrix import MatrixArgs as Args  # noqa: E402
from rhpc_env.lab.training.matrix import (  # noqa: E402
    check_attack_start,
    check_models,
    heatmap,
    load_exploit,
    run_matrix,
    to_markdown,
    validate,
    with_exploitability,
    with_models_resolved,
)
from rhpc_env.lab.training.writes import atomic_write_bytes  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse and check every input, then run the matrix and write its files under ``--out``."""
    args = parse_args(Args, Args.CONFIG, argv, description=__doc__, validate=validate)
    try:
        check_attack_start(args)
        args = with_models_resolved(args)
        check_models(args)
        check_writable_folder(Path(args.out), "--out")
    except (ConfigError, NotWritableError) as err:
        fail(err)
    exploit = load_exploit(args)
    start = time.perf_counter()
    rows = with_exploitability(run_matrix(args, exploit), exploit)
    out = Path(args.out)
    atomic_write_bytes(out / "matrix.md", to_markdown(rows, args, exploit).encode())
    atomic_write_bytes(out / "matrix.png", heatmap(rows, args))
    print(f"wrote {out}/matrix.md, matrix.csv, matrix.json, matrix.png in "
          f"{time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
