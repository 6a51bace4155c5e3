"""Small array helpers shared by the layers (no project imports, so any module may use them)."""

from __future__ import annotations

import numpy as np


def readonly(a: np.ndarray) -> np.ndarray:
    """``a`` itself if read-only, else a read-only view of it. Kernels see constant inputs such
    as the graph's (read-only) adjacency as read-only arrays whoever passes them, so that numba
    compiles one specialisation, not one per writeable flag."""
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


__all__ = ["readonly"]
