"""Moved to :mod:`rhpc_env.envs.render` (issue 19: the layout of DESIGN.md 6).

This path keeps working for code written against it and warns (DeprecationWarning) on
import."""

import warnings as _warnings

from rhpc_env.envs.render import *  # noqa: F403

_warnings.warn("rhpc_env.render moved to rhpc_env.envs.render; import it from there",
               DeprecationWarning, stacklevel=2)
