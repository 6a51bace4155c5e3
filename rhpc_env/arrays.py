"""Small array helpers shared by the layers (no project imports, so any module may use them):
read-only views for the kernels, and the splicing of batch rows that restarts members of a
batched state one by one (``rhpc_env.sim.reset_members``)."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import numpy as np

T = TypeVar("T")


def readonly(a: np.ndarray) -> np.ndarray:
    """``a`` itself if read-only, else a read-only view of it. Kernels see constant inputs such
    as the graph's (read-only) adjacency as read-only arrays whoever passes them, so that numba
    compiles one specialisation, not one per writeable flag."""
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def splice(old: np.ndarray, fresh: np.ndarray, mask: np.ndarray, axis: int = 0) -> np.ndarray:
    """A copy of ``old`` with ``fresh``'s rows at the True places of ``mask`` along ``axis``
    (the batch axis)."""
    out = old.copy()
    out[(slice(None),) * axis + (mask,)] = fresh
    return out


def splice_fields(old: T, fresh: T, mask: np.ndarray) -> T:
    """A copy of the dataclass ``old`` (batch-first arrays) with ``fresh``'s rows at the True
    places of ``mask``; integer fields (iteration counts, sizes) take the larger. None stays
    None."""
    out = {}
    for f in dataclasses.fields(old):
        a, b = getattr(old, f.name), getattr(fresh, f.name)
        if a is not None:
            out[f.name] = splice(a, b, mask) if isinstance(a, np.ndarray) else max(a, b)
    return dataclasses.replace(old, **out)


def spread_fields(small: T, mask: np.ndarray) -> T:
    """The dataclass ``small`` (batch-first arrays, one row per True of ``mask``) at the full
    batch: its rows at the True places of ``mask``, zeros elsewhere. Other fields (None
    included) stay as they are."""
    out = {}
    for f in dataclasses.fields(small):
        a = getattr(small, f.name)
        if isinstance(a, np.ndarray):
            full = np.zeros((len(mask),) + a.shape[1:], dtype=a.dtype)
            full[mask] = a
            out[f.name] = full
    return dataclasses.replace(small, **out)


__all__ = ["readonly", "splice", "splice_fields", "spread_fields"]
