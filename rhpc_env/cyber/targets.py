"""The threat model's targets: which links of a member the adversary has compromised.

``../shared/DESIGN.md`` section 2 (eq. fdi_model): at most ``f`` incoming links per DG are
compromised. ``fdi.links`` fixes them as (sender, receiver) DG names; otherwise
:func:`draw_compromised` draws ``fdi.per_node`` (at most ``f``) incoming links of every receiver
at reset from the member's own generator, one receiver after another, so that a member's targets
do not depend on the rest of the batch. Only graph links can be compromised. Injections act on
the compromised links of the attacked members only (:func:`targets`; an attack-free twin is not
attacked); when they act is :mod:`rhpc_env.cyber.attacks`'s.
"""

from __future__ import annotations

import numpy as np

from rhpc_env.config.schema import FDIConfig
from rhpc_env.cyber.graph import CommGraph


def draw_compromised(fdi: FDIConfig, graph: CommGraph, rng: np.random.Generator) -> np.ndarray:
    """(N, N) bool, [receiver, sender]: the configured links, or ``per_node`` incoming links of
    each receiver drawn without replacement (no draw for a receiver without senders)."""
    n = graph.n
    comp = np.zeros((n, n), dtype=bool)
    if fdi.links is not None:
        names = list(graph.names)
        for src, dst in fdi.links:
            comp[names.index(dst), names.index(src)] = True
        return comp & graph.adj
    for i in range(n):
        senders = np.flatnonzero(graph.adj[i])
        take = min(fdi.per_node, len(senders))
        if take:
            comp[i, rng.choice(senders, size=take, replace=False)] = True
    return comp


def targets(compromised: np.ndarray, attacked: np.ndarray) -> np.ndarray:
    """(B, N, N) bool: the links where injections act, the ``compromised`` links (B, N, N) of
    the ``attacked`` members (B,)."""
    return compromised & attacked[:, None, None]


__all__ = ["draw_compromised", "targets"]
