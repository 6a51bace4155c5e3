"""Reproduce the paper's four case studies, their figures and the claims table in one command.

    python train/reproduce.py [--out results/reproduce] [--seeds 5] [--predictor lstm]
                              [--physics dynamic quasi_static]

Grid-connected and islanded, each with the activation function (RHPC) and without (traditional),
under the paper's mixed faults: delays up to 20 ms, packet loss alpha = 0.1, an exponentially
unbounded FDI from t = 2 s on a randomly chosen incoming link of every node (f = 1), on fixed
seeds, under each physics model (default both: the dynamic RMS model, the default, and the
quasi-static one beside it). Writes, under ``--out``:

* ``<mode>_<protocol>.png``: P and Q outputs, standardized P and Q increments (seed 0, the first
  physics model; ``<mode>_<protocol>_quasi_static.png`` for the other), like the paper's Figs.
  5-6 and 8-9; ``<mode>_load.png``: the total load fluctuation (Figs. 4, 7);
  ``<mode>_dynamics.png``: the GFMs' power and frequency under both protocols (dynamic model);
* ``claims.json`` (rows with keys claim, mode, physics, paper, ours_rhpc, ours_traditional,
  definition) and ``claims.md``: every figure the case studies report beside ours (mean over
  seeds), both physics side by side, each metric defined in one line;
* ``stability.json`` / ``stability.md``: the paper's Lemma 2 and Theorem 1 checked on the same
  case studies (:mod:`rhpc_env.lab.stability`), and ``stability_islanded_rhpc.png``.

A command line over :mod:`rhpc_env.lab.reproduce` (the claims, their definitions, the figures).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.lab import reproduce  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/reproduce"))
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per case")
    parser.add_argument("--predictor", choices=["hold", "lstm"], default=None,
                        help="packet-loss predictor (default: the config's)")
    parser.add_argument("--physics", nargs="+", choices=reproduce.PHYSICS,
                        default=list(reproduce.PHYSICS),
                        help="physics models to run (default both; the first gets the "
                             "unsuffixed figures)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.out.is_file():
        parser.error(f"--out must be a folder, got the file {str(args.out)!r}")
    warnings.filterwarnings("ignore", message=".*numba.*")
    reproduce.run(args.out, args.seeds, args.predictor, args.physics)
    return 0


if __name__ == "__main__":
    sys.exit(main())
