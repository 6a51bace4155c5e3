"""Time-scale separation of the primary and secondary layers (DESIGN.md 2b), measured, and how
the case-study results move as it changes.

    python train/timescales.py [--out train/results] [--seeds 5]

A command line over :mod:`rhpc_env.lab.timescales` (the variants, the settling times, the
case-study figures): for each variant of the secondary step size c, the GFM filter tau_f and the
GFL lag tau_gfl on the islanded feeder, the primary layer's 2 % settling time after a load step,
the secondary layer's, and the dynamic case studies' headline figures. Writes
``timescales.json`` and ``timescales.md`` under ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from rhpc_env.lab import timescales  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/timescales"))
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per case")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    warnings.filterwarnings("ignore", message=".*numba.*")
    timescales.run(args.out, args.seeds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
