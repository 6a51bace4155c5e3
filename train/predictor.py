"""Train the LSTM packet-loss predictor on attack-free trajectories and ship its weights.

    python train/predictor.py               # simulator data -> rhpc_env/control/lstm_predictor.npz
    python train/predictor.py --max-minutes 2 --runs 16
    python train/predictor.py --synthetic --out /tmp/p.npz   # synthetic ramps, a quick look

A command line over :mod:`rhpc_env.lab.predictor_training` (the data, the channel, the net, the
training loop, the held-out report and the atomic writes are described there): every node's
attack-free stream is one training sequence, trained with teacher forcing through the
simulator's link model (delays 0..--max-delay steps, packet loss --loss-prob, both by default
the configs' ``comm`` section), and scored on held-out runs against hold. The weights go to
``--out``, the report beside them as .json.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.control.predictor import DEFAULT_WEIGHTS  # noqa: E402
from rhpc_env.lab import predictor_training  # noqa: E402


def parser() -> argparse.ArgumentParser:
    """The flags (their defaults are the library's)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS,
                   help="weights file (.npz); the report goes beside it as .json "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of data, split, masks, init")
    p.add_argument("--epochs", type=int, default=300, help="max passes over the training data")
    p.add_argument("--max-minutes", type=float, default=5.0, help="training time budget")
    p.add_argument("--configs", nargs="+", default=["islanded", "grid_connected"],
                   help="scenario configs to draw attack-free runs from")
    p.add_argument("--runs", type=int, default=32, help="runs per config")
    p.add_argument("--steps", type=int, default=1000, help="steps per run (the scenarios' episode)")
    p.add_argument("--hidden", type=int, default=8, help="LSTM hidden size")
    p.add_argument("--window", type=int, default=200, help="training window (steps)")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-2)
    p.add_argument("--loss-prob", type=float, default=None,
                   help="packet-loss probability (default: the configs' comm.loss_prob; 0.1)")
    p.add_argument("--max-delay", type=int, default=None,
                   help="max link delay in steps (default: the configs' comm.tau_max_s / dt_s; 2)")
    p.add_argument("--test-frac", type=float, default=0.2, help="fraction of runs held out")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--synthetic", action="store_true",
                   help="train on synthetic ramps instead of the simulator (needs --out)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    if args.synthetic and Path(args.out).resolve() == DEFAULT_WEIGHTS.resolve():
        p.error("--synthetic would overwrite the shipped weights; pass --out elsewhere")
    report = predictor_training.run(
        args.out, configs=args.configs, synthetic=args.synthetic, runs=args.runs,
        steps=args.steps, seed=args.seed, loss_prob=args.loss_prob, max_delay=args.max_delay,
        hidden=args.hidden, epochs=args.epochs, max_minutes=args.max_minutes,
        window=args.window, batch_size=args.batch_size, lr=args.lr, test_frac=args.test_frac,
        threads=args.threads)
    if not report["beats_hold"]:
        print("WARNING: the LSTM does not beat hold on held-out lost steps", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
