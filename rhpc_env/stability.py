"""Moved to :mod:`rhpc_env.lab.stability` (issue 19: the layout of DESIGN.md 6).

This path keeps working for code written against it and warns (DeprecationWarning) on
import."""

import warnings as _warnings

from rhpc_env.lab.stability import *  # noqa: F403

_warnings.warn("rhpc_env.stability moved to rhpc_env.lab.stability; import it from there",
               DeprecationWarning, stacklevel=2)

if __name__ == "__main__":  # python -m rhpc_env.stability still runs it
    import sys as _sys

    from rhpc_env.lab.stability import main as _main

    _main(_sys.argv[1:])
