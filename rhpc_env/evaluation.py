"""Moved to :mod:`rhpc_env.lab.evaluation` (issue 19: the layout of DESIGN.md 6).

This path keeps working for code written against it and warns (DeprecationWarning) on
import."""

import warnings as _warnings

from rhpc_env.lab.evaluation import *  # noqa: F403

_warnings.warn("rhpc_env.evaluation moved to rhpc_env.lab.evaluation; import it from there",
               DeprecationWarning, stacklevel=2)
