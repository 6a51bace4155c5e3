"""Train a stealthy false-data-injection attacker against the RHPC reference defender.

    python train/adversary.py                      # defaults: configs/train/adversary.yaml
    python train/adversary.py --env RHPC-GridConnected-v0 --total-timesteps 1000000
    python train/adversary.py --defender wmsr      # a best response to another defender
    python train/adversary.py --defender rhpc-tuned --defender-model DEFENDER.zip
    python train/adversary.py --resume             # continue the latest run (--run-name: that one)
    python train/adversary.py --run-name NAME --overwrite   # replace run NAME

Stable-Baselines3 PPO on the batched vector env of the attacker's view (``RHPC-Islanded-v0`` by
default: the paper's RHPC defender with its fixed sigma inside; ``--defender`` puts another one
inside, a protocol of ``rhpc_env.lab.evaluation.DEFENDERS`` or a trained defender, which makes the
run a best response to that defender, see ``train/exploit.py``). The attacker's reward is its
damage against the attack-free twin minus a penalty per detector alarm on its links minus an
energy cost (see ``rhpc_env.envs.parallel.RHPCParallelEnv``).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``) and ``<out>/latest.json`` names the
newest. A run folder holds ``args.json`` (written first), tensorboard logs under ``tb/``,
atomic checkpoints under ``checkpoints/`` (every ``--checkpoint-every`` steps and at the end)
and, at the end, ``model.zip`` and ``report.json`` / ``report.md``: damage, alarm rate and time
to detection of the learned attacker beside every scripted attack (``configs/attacks``, acting
through the attacker's action space in the direct form, :data:`SCRIPTED_FORM`), on
``--eval-seeds`` held-out seeds (mean, median, bootstrap 95 % interval), and whether the
learned attacker is *stealthy and strongest*: its mean and its median damage above every
scripted attack's, at an alarm rate of at most ``--alarm-budget`` (0.01) per compromised
link-step.

The default recipe (``configs/train/adversary.yaml``): the ``hold`` action form (the attacker
writes the packet; a = 0 freezes what the receiver sees), Monte-Carlo returns (``gae_lambda``
1, ``gamma`` 0.999, a whole episode per env and rollout: an alarm is immediate, the damage of a
frozen value builds up over seconds, and shorter advantage horizons taught the policy to trade
the second for the first), a moderate exploration noise (``log_std_init`` -1.6: in hold form the
noise integrates into the value the receiver sees; -2.3 left the deterministic policy drifting
out of the receivers' trust on a quarter of the seeds, -1 buried the signal in noise) and 0.5
per alarm.

``--resume`` continues a run from its newest checkpoint that loads (a torn one is skipped, and
said so) with the arguments in its ``args.json``; of the flags given with it, only those in
``rhpc_env.lab.training.best_response.MAY_CHANGE`` may differ from the run's (a larger
``--total-timesteps`` extends it).
``--overwrite`` replaces only a run folder of this script (its ``.rhpc-run.json``), never other
files; a run holds the lock ``<run folder>/.rhpc-run.lock`` while it runs, so a second run,
resume or overwrite of the same folder is refused. Every argument, ``--defender-model``
(loaded dry) and ``--out`` (writable) are checked before anything is written. Ctrl-C or
SIGTERM while training writes a checkpoint of the weights so far and ends with one line
("interrupted at N steps; checkpoint written to ...; continue with --resume"), status 130 or
143.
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
from rhpc_env.lab.training.best_response import AdversaryArgs as Args  # noqa: E402
from rhpc_env.lab.training.best_response import best_response  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, then train and report one best response in its run folder."""
    args = parse_args(Args, Args.CONFIG, argv, description=__doc__)
    start = time.perf_counter()
    try:
        best_response(args, explicit_flags(Args, argv), start)
    except (RunError, ConfigError, NotWritableError) as err:
        fail(err)
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
