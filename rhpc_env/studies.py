"""Moved to :mod:`rhpc_env.lab.studies` (issue 19: the layout of DESIGN.md 6).

This path keeps working for code written against it and warns (DeprecationWarning) on
import."""

import warnings as _warnings

from rhpc_env.lab.studies import *  # noqa: F403

_warnings.warn("rhpc_env.studies moved to rhpc_env.lab.studies; import it from there",
               DeprecationWarning, stacklevel=2)
