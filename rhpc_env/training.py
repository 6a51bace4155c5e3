"""Moved to :mod:`rhpc_env.lab.training` (issue 19: the layout of DESIGN.md 6).

This path keeps working for code written against it and warns (DeprecationWarning) on
import."""

import warnings as _warnings

from rhpc_env.lab.training import *  # noqa: F403

_warnings.warn("rhpc_env.training moved to rhpc_env.lab.training; import it from there",
               DeprecationWarning, stacklevel=2)
