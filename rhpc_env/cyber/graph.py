"""The communication graph of the secondary layer: its adjacency, Assumption 2, connectivity,
r-robustness and W-MSR's F against it.

:func:`comm_graph` builds a :class:`CommGraph` from plain arguments (the DG names, which are
GFMs, the edges as DG-name pairs, undirected unless ``directed`` (then (sender, receiver)), the
pinned GFMs, W-MSR's F); it imports nothing of the configuration, whose
:func:`rhpc_env.config.build_graph` adapts a scenario to it. adj (N, N) bool, adj[i, j] = True
when DG i receives from DG j (no self loops). SCADA (node 0 of the paper, not a row of adj) sends
to the pinned GFMs N0 (default every GFM). Errors are :class:`~rhpc_env.errors.ConfigError` in
the one format (:func:`rhpc_env.errors.refuse`), naming the scenario field they concern
(``comm.edges``, ``control.pinned``, ``control.wmsr_f``).

Assumption 2 (paper, asm:topology): the subgraph of SCADA and the GFMs contains a spanning tree
rooted at SCADA (SCADA -> pinned GFMs, then GFM -> GFM links), and every GFL is reached by a
directed path from at least one GFM (through any nodes). :func:`check_assumption2` raises
naming ``comm.edges`` and the first unreachable DG.

Connectivity: Assumption 2 holds in a graph of two components when SCADA pins a GFM in each,
but then the parts share nothing but SCADA's reference and no consensus forms across them, so
:func:`check_connected` requires one component (links taken in either direction).

r-robustness (LeBlanc et al. 2013): a set S is r-reachable if some node of S has at least r
in-neighbours outside S; the graph is r-robust if for every pair of nonempty disjoint sets at
least one is r-reachable. :func:`r_robustness` returns the largest such r by brute force over all
pairs of subsets (fine for N <= ~12). W-MSR with parameter F is guaranteed under F-local attacks
when the graph is (2F + 1)-robust.

W-MSR's F (``control.wmsr_f``, checked by :func:`check_wmsr` when ``control.protocol`` is
``wmsr``). The protocol drops, per dimension, up to F neighbour values above a node's own and up
to F below (fewer if fewer exist), then averages the rest, or holds its own value when none is
left. A node with 1 <= in-degree <= F therefore drops every neighbour whose value differs from
its own: it never moves toward its neighbours, and consensus is impossible. That is an error. A
node with F < in-degree < 2F + 1 can still be left with no neighbour (when its neighbours'
values straddle its own), and a graph that is not (2F + 1)-robust loses W-MSR's guarantee:
those only weaken the protocol (unit tests and ablations use them on purpose), so they are
warnings, each naming the nodes and degrees or the robustness. The robustness is checked for
N <= MAX_BRUTE_FORCE_NODES (the brute force), not beyond.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rhpc_env.errors import refuse

MAX_BRUTE_FORCE_NODES = 12


@dataclass(frozen=True, eq=False)
class CommGraph:
    """The DG communication graph.

    names (N,) DG names; adj (N, N) bool receiver x sender; pinned, is_gfm (N,) bool; edges: the
    directed links as (sender, receiver) index pairs, sorted (both directions of an undirected
    config edge). The arrays are read-only.
    """

    names: tuple[str, ...]
    adj: np.ndarray
    pinned: np.ndarray
    is_gfm: np.ndarray
    edges: tuple[tuple[int, int], ...]

    @property
    def n(self) -> int:
        return len(self.names)

    def in_neighbours(self, i: int) -> tuple[int, ...]:
        """Indices of the DGs that DG i receives from."""
        return tuple(int(j) for j in np.flatnonzero(self.adj[i]))


def adjacency(
    names: Sequence[str], edges: Sequence[tuple[str, str]], directed: bool
) -> np.ndarray:
    """(N, N) bool receiver x sender from DG-name pairs ((sender, receiver) when directed)."""
    index = {name: k for k, name in enumerate(names)}
    adj = np.zeros((len(names), len(names)), dtype=bool)
    for k, (src, dst) in enumerate(edges):
        if src not in index or dst not in index or src == dst:
            raise refuse(f"comm.edges[{k}]", f"a pair of two different DGs, each one of "
                         f"{list(names)}", (src, dst))
        adj[index[dst], index[src]] = True
        if not directed:
            adj[index[src], index[dst]] = True
    return adj


def comm_graph(
    names: Sequence[str],
    is_gfm: Sequence[bool],
    edges: Sequence[tuple[str, str]],
    *,
    directed: bool = False,
    pinned: Sequence[str] | None = None,
    wmsr_f: int | None = None,
    check: bool = True,
) -> CommGraph:
    """The communication graph of the DGs ``names`` (``is_gfm`` each) linked by ``edges``
    (DG-name pairs, (sender, receiver) when ``directed``); SCADA pins the GFMs named in
    ``pinned`` (None: every GFM). With ``check`` it must satisfy Assumption 2, be one component
    and, where W-MSR runs with F = ``wmsr_f`` (None: it does not), carry that F."""
    names = tuple(names)
    adj = adjacency(names, edges, directed)
    gfm = np.array(is_gfm, dtype=bool)
    if pinned is None:
        pins = gfm.copy()
    else:
        pins = np.array([name in pinned for name in names], dtype=bool) & gfm
    if check:
        check_assumption2(adj, gfm, pins, names)
        check_connected(adj, names)
        if wmsr_f is not None:
            check_wmsr(adj, wmsr_f, names)
    receivers, senders = np.nonzero(adj)
    links = tuple(sorted((int(j), int(i)) for i, j in zip(receivers, senders, strict=True)))
    for a in (adj, pins, gfm):
        a.setflags(write=False)
    return CommGraph(names, adj, pins, gfm, links)


def reachable(
    adj: np.ndarray, sources: np.ndarray, allowed: np.ndarray | None = None
) -> np.ndarray:
    """(N,) bool: nodes reached by directed paths from ``sources`` (N,) bool (included), moving
    only through ``allowed`` nodes (default all)."""
    adj = np.asarray(adj, dtype=bool)
    allowed = np.ones(adj.shape[0], dtype=bool) if allowed is None else np.asarray(allowed, bool)
    seen = np.asarray(sources, dtype=bool) & allowed
    while True:
        nxt = seen | (allowed & (adj & seen[None, :]).any(axis=1))
        if np.array_equal(nxt, seen):
            return seen
        seen = nxt


def check_assumption2(
    adj: np.ndarray, is_gfm: np.ndarray, pinned: np.ndarray, names: tuple[str, ...]
) -> None:
    """Raise a :class:`~rhpc_env.errors.ConfigError` (field ``comm.edges``) unless Assumption 2
    holds.

    GFMs: reached from SCADA over SCADA -> pinned GFM links and GFM -> GFM links only (the
    spanning tree rooted at node 0 of the SCADA + GFM subgraph). GFLs: each reached by a directed
    path from some GFM through any DGs.
    """
    is_gfm = np.asarray(is_gfm, dtype=bool)
    pinned = np.asarray(pinned, dtype=bool) & is_gfm
    if not pinned.any():
        raise refuse("control.pinned", "names of GFMs, at least one (Assumption 2 needs a GFM "
                     "pinned to SCADA)", got="no GFM pinned")
    from_scada = reachable(adj, pinned, allowed=is_gfm)
    for k in np.flatnonzero(is_gfm & ~from_scada):
        raise refuse(
            "comm.edges", f"links that reach every GFM from SCADA through the pinned GFMs "
            f"{[names[i] for i in np.flatnonzero(pinned)]} and GFM-GFM links (Assumption 2: "
            "the SCADA + GFM subgraph needs a spanning tree rooted at SCADA)",
            got=f"GFM {names[k]!r} unreachable")
    from_gfm = reachable(adj, is_gfm)
    for k in np.flatnonzero(~is_gfm & ~from_gfm):
        raise refuse("comm.edges", "links that reach every GFL by a directed path from a GFM "
                     "(Assumption 2)", got=f"GFL {names[k]!r} unreachable")


def components(adj: np.ndarray) -> list[tuple[int, ...]]:
    """The connected components of the graph, its links taken in either direction: sorted node
    indices each, ordered by their first node."""
    both = np.asarray(adj, dtype=bool) | np.asarray(adj, dtype=bool).T
    left = np.ones(both.shape[0], dtype=bool)
    parts = []
    while left.any():
        start = np.zeros_like(left)
        start[np.argmax(left)] = True
        part = reachable(both, start)
        parts.append(tuple(int(k) for k in np.flatnonzero(part)))
        left &= ~part
    return parts


def check_connected(adj: np.ndarray, names: tuple[str, ...]) -> None:
    """Raise a :class:`~rhpc_env.errors.ConfigError` (field ``comm.edges``) unless the DGs'
    graph is one component (its links in either direction; SCADA's pinning links do not join
    parts)."""
    parts = components(adj)
    if len(parts) > 1:
        listed = " and ".join(str([names[k] for k in part]) for part in parts)
        raise refuse(
            "comm.edges", "links that join the DGs into one graph (parts share nothing but "
            "SCADA's reference, so no consensus forms across them, though Assumption 2 holds in "
            "each part when SCADA pins a GFM there; link the parts)",
            got=f"{len(parts)} parts, {listed}")


def check_wmsr(adj: np.ndarray, f: int, names: tuple[str, ...]) -> None:
    """W-MSR's F against the graph (module docstring): a :class:`~rhpc_env.errors.ConfigError`
    (field ``control.wmsr_f``) when a node has 1 <= in-degree <= F, a warning for the nodes with
    F < in-degree < 2F + 1 and one when the graph is not (2F + 1)-robust (N <= 12)."""
    if f < 1:
        return
    degree = np.asarray(adj, dtype=bool).sum(axis=1)
    listens = degree >= 1  # a node with no in-neighbour (a GFM that only SCADA feeds) trims nothing

    def listed(mask: np.ndarray) -> str:
        return ", ".join(f"{names[k]} ({degree[k]})" for k in np.flatnonzero(mask))

    deaf = listens & (degree <= f)
    if deaf.any():
        raise refuse(
            "control.wmsr_f", f"an integer in [0, {int(degree[listens].min()) - 1}] for this "
            f"graph (W-MSR drops up to F neighbour values above a node's own and F below, so a "
            f"node with at most F in-neighbours drops every neighbour that differs from it and "
            f"never moves toward them; with F = {f} these have at most F, in-degree in "
            f"brackets: {listed(deaf)})", f)
    thin = listens & (degree < 2 * f + 1)
    if thin.any():
        warnings.warn(
            f"control.wmsr_f = {f}: these nodes have fewer than 2F + 1 = {2 * f + 1} "
            f"in-neighbours (in-degree in brackets), so W-MSR can leave them none to average "
            f"(they then hold their own value): {listed(thin)}", stacklevel=3)
    if len(names) <= MAX_BRUTE_FORCE_NODES:
        r = r_robustness(adj)
        if r < 2 * f + 1:
            warnings.warn(
                f"control.wmsr_f = {f}: the communication graph is {r}-robust, not "
                f"(2F + 1) = {2 * f + 1}-robust, so W-MSR's resilience guarantee against F-local "
                "attacks (LeBlanc et al. 2013) does not hold", stacklevel=3)


def r_robustness(adj: np.ndarray) -> int:
    """The largest r for which the graph is r-robust (LeBlanc et al. 2013), by brute force.

    reach(S) = max over i in S of |in-neighbours of i outside S|; the result is the minimum over
    all pairs of nonempty disjoint subsets (S1, S2) of max(reach(S1), reach(S2)). 0 for N < 2.
    """
    adj = np.asarray(adj, dtype=bool)
    n = adj.shape[0]
    if n < 2:
        return 0
    if n > MAX_BRUTE_FORCE_NODES:
        raise ValueError(f"brute force is limited to {MAX_BRUTE_FORCE_NODES} nodes, got {n}")
    masks = np.arange(1, 2**n)
    member = ((masks[:, None] >> np.arange(n)[None, :]) & 1).astype(bool)  # (S, N)
    outside_in = (~member).astype(int) @ adj.T.astype(int)  # [S, i] in-neighbours of i not in S
    reach = np.where(member, outside_in, -1).max(axis=1)  # (S,)
    disjoint = (masks[:, None] & masks[None, :]) == 0
    pair_reach = np.maximum(reach[:, None], reach[None, :])
    return int(pair_reach[disjoint].min())


__all__ = ["MAX_BRUTE_FORCE_NODES", "CommGraph", "adjacency", "check_assumption2",
           "check_connected", "check_wmsr", "comm_graph", "components", "r_robustness",
           "reachable"]
