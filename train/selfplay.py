"""Train the attacker and the defender together with RLlib: multi-agent PPO, roles in turn.

    python train/selfplay.py                       # defaults: configs/train/selfplay.yaml
    python train/selfplay.py --phases 6 --iters-per-phase 5 --num-env-runners 4
    python train/selfplay.py --resume              # continue the latest run after its last phase
    python train/selfplay.py --resume --phases 8   # ... and extend it to 8 phases
    python train/selfplay.py --address auto --num-env-runners 32   # on a running Ray cluster
    python train/selfplay.py --measure-scaling     # env steps/s with 1, 2, 4 env runners

Needs ``ray[rllib]``, which pins gymnasium 1.2.2: install it in its own virtual environment
(``pip install torch==2.13.0 && pip install -e ".[rllib]"``). Ray is imported only after the
arguments are checked, so ``--help`` and the argument errors work without it.

RLlib's new API stack: PPO on ``ParallelPettingZooEnv(rhpc_env.parallel_env(<scenario>))``
(registered with ``ray.tune.registry.register_env``; the creator imports ``rhpc_env`` inside
each env runner, so the runners need nothing but the installed package), one RLModule per
role (``attacker``, ``defender``, the agent id being the module id; policy and value function
in separate networks, the defender's returns being in the -100s), observations mean-std
filtered per agent (an env-to-module connector whose statistics are synced between runners and
saved in the checkpoints). Without ``--address`` the script starts a Ray cluster of its own
(``ray.init(address="local")``, a CPU per env runner, at least the machine's cores); with it,
it joins a running one, whose nodes must have this package installed.

Training runs in ``--phases`` phases of ``--iters-per-phase`` iterations; phase 1 trains the
attacker, phase 2 the defender, and so on (RARL, Pinto et al. 2017): ``policies_to_train``
names the phase's role, the other role keeps acting with its (stochastic) policy and its
weights do not change (its observation statistics keep updating: the filter is per agent,
not per trained module).

Every run writes its own folder ``<out>/<run name>/`` (default name
``<env>__seed<seed>__<UTC time>``, or ``--run-name``; ``<out>/latest.json`` names the newest):
``args.json`` first, after every phase ``phases/phase_<p>/`` (RLlib's ``save_to_path`` into a
hidden temporary folder, renamed when complete, with the phases' statistics in
``selfplay.json``) and ``state.json``, at the end ``report.json`` and ``report.md``. ``--resume``
continues after the newest phase that restores (a damaged one is skipped, and said so), with
the arguments in the run's ``args.json``; of the flags given with it only those in
``MAY_CHANGE`` may differ from the run's (a larger ``--phases`` extends it; ``--address`` and
``--num-env-runners`` may move it to a cluster). A resumed run has the phase's weights,
optimizer states and observation statistics; its random streams are new ones. ``--overwrite``
replaces only a run folder of this script (its ``.rhpc-run.json``), and a running run's folder
(locked: its ``.rhpc-run.lock``) is neither shared, resumed nor overwritten.

The report gives, per phase, the mean episode reward of each role over the episodes that phase
completed, then the final policies (deterministic: the Gaussian's mean) on held-out seeds: the
attacker against the paper's fixed sigma (the RHPC reference) and against the trained defender,
and the trained defender beside the paper's sigma without attack.

``--measure-scaling`` builds the algorithm with each of ``--scaling-runners`` env runners and
times sampling only (``EnvRunner.sample`` on every runner at once, after a warm-up), the env's
own share of each runner's sampling time (the time inside ``RHPCParallelEnv.step`` and
``reset``), a cProfile of one runner and one training iteration (sampling against learning),
and writes ``<scaling-out>/selfplay_scaling.md`` and ``.json``.

A command line over :mod:`rhpc_env.lab.selfplay` (the arguments, the phase loop, the final
evaluation by :func:`rhpc_env.lab.evaluation.evaluate`, the report), :mod:`rhpc_env.lab.rllib`
(the RLlib plumbing), :mod:`rhpc_env.lab.selfplay_phases` (the phase checkpoints) and
:mod:`rhpc_env.lab.selfplay_scaling` (``--measure-scaling``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.config import ConfigError  # noqa: E402
from rhpc_env.lab.rllib import require_ray  # noqa: E402
from rhpc_env.lab.selfplay import SCRIPT, selfplay, validate  # noqa: E402
from rhpc_env.lab.selfplay import SelfPlayArgs as Args  # noqa: E402
from rhpc_env.lab.selfplay_scaling import write_scaling  # noqa: E402
from rhpc_env.lab.training import (  # noqa: E402
    NotWritableError,
    RunError,
    explicit_flags,
    fail,
    parse_args,
)


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, then measure the sampling throughput (``--measure-scaling``) or
    train, evaluate and report one self-play run in its run folder."""
    args = parse_args(Args, SCRIPT, argv, description=__doc__, validate=validate)
    if args.measure_scaling:
        require_ray()
        write_scaling(args)
        return 0
    start = time.perf_counter()
    try:
        selfplay(args, explicit_flags(Args, argv), start)
    except (RunError, ConfigError, NotWritableError) as err:
        fail(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
