"""Moved to :mod:`rhpc_env.lab.bench` (issue 19: the layout of DESIGN.md 6).

This path keeps working for code written against it and warns (DeprecationWarning) on
import."""

import warnings as _warnings

from rhpc_env.lab.bench import *  # noqa: F403

_warnings.warn("rhpc_env.bench moved to rhpc_env.lab.bench; import it from there",
               DeprecationWarning, stacklevel=2)

if __name__ == "__main__":  # python -m rhpc_env.bench still runs it
    import sys as _sys

    from rhpc_env.lab.bench import main as _main

    _main(_sys.argv[1:])
