"""Train the defender's attention sensitivities with RL against a population of attackers.

    python train/defender.py                       # defaults: configs/train/defender.yaml
    python train/defender.py --attacker-models '{"adversary": "runs/adversary"}'
    python train/defender.py --policy state        # sigma from the observation, beside the default
    python train/defender.py --resume              # continue the latest run after its last round
    python train/defender.py --resume --rounds 6   # ... and extend it to 6 rounds

Each round has two phases, as in PSRO (Lanctot et al. 2017): the defender (SB3 PPO over
sigma_1..3, or per node) trains against the population, one opponent drawn per env and episode:
no attack, every scripted attack of ``configs/attacks`` (in the action form the evaluation uses)
and every learned attacker so far (those given with ``--attacker-models`` and one per finished
round); then a fresh best-response attacker is trained against the frozen defender by
``train/adversary.py``'s routine (its recipe and defaults; ``--defender rhpc-tuned``) and joins the
population. The meta-strategy (how often each opponent is drawn) is uniform in round 1; from
round 2 on, each opponent's weight is multiplied by 1 + ``meta_gain`` times the last defender's
shortfall against the paper's sigma there (``meta_strategy``, on training-side seeds,
written to ``rounds/round_<r>/meta.json``): the population-average reward alone trades the
attacks it loses to for those it wins big on. The run's defender is the round's defender that
fell least short against its worst opponent in those evaluations (``select_round``;
``selection.json`` holds the last one). PPO explores with gSDE noise held over each rollout
(``use_sde``: per-step noise on sigma averages out in a loop that reacts over a second), on
Monte-Carlo returns, behind a ``VecNormalize`` whose statistics carry over the rounds.
``--policy constant`` (default) learns one sigma (the policy sees a constant,
:class:`agents.policies.ConstantFeatures`); ``--policy state`` makes sigma a function of the
defender's observation (detector statistics, spreads, attention weights). On the default
budget the constant one is the better of the two (``train/results/defender_report.md`` and
``defender_state_report.md``).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``; ``<out>/latest.json`` names the newest):
``args.json`` first, after every round ``rounds/round_<r>/`` (``defender.zip``, atomically, and
the round's attacker run ``attacker/`` with its ``model.zip``) and ``state.json``, at the end
``defender.zip`` and the report. ``--resume`` continues after the newest round whose two models
load (a torn one is skipped, and said so), with the arguments in the run's ``args.json``; of
the flags given with it only those in ``MAY_CHANGE`` may differ from the run's (a larger
``--rounds`` extends it). Ctrl-C or SIGTERM in a round's defender phase writes a checkpoint of
the defender so far (``rounds/round_<r>/checkpoints/``), in its attacker phase the attacker's
run writes one, and ``rounds/round_<r>/interrupted.json`` records the phase: ``--resume``
continues that round there (a round a crash left unfinished is redone whole); the command
ends with one line, status 130 or 143. ``--overwrite`` replaces only a run folder of this
script, a running run's folder (locked: its ``.rhpc-run.lock``) is refused, and every
argument, every ``--attacker-models`` model (loaded dry: its sidecar files, its role, its
spaces) and ``--out`` (writable) are checked before anything is written.

The report (``report.json``, ``report.md``) sets the tuned defender beside the paper's fixed
sigma on ``--eval-seeds`` held-out seeds (never used in training), against no attack, every
scripted attack and every learned attacker of the population: the defender's episodic reward
(mean, median, bootstrap 95 % interval, and the paired interval of the difference), the damage
and the alarm rate.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.config import ConfigError  # noqa: E402
from rhpc_env.lab.training import (  # noqa: E402
    NotWritableError,
    RunError,
    explicit_flags,
    fail,
    parse_args,
    run_script,
)
from rhpc_env.lab.training.population import DefenderArgs as Args  # noqa: E402
from rhpc_env.lab.training.rounds import claim, train_population  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, then play the rounds in the run folder and write the report."""
    args = parse_args(Args, Args.CONFIG, argv, description=__doc__)
    start = time.perf_counter()
    try:
        with claim(args, explicit_flags(Args, argv)) as run:
            train_population(run, start)
    except (RunError, ConfigError, NotWritableError) as err:
        fail(err)
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
