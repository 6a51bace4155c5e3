"""Communication graph of the secondary layer, Assumption 2 and r-robustness.

adj (N, N) bool, adj[i, j] = True when DG i receives from DG j (no self loops). The config's
``comm.edges`` are DG-name pairs, undirected unless ``comm.directed`` (then (sender, receiver)).
SCADA (node 0 of the paper, not a row of adj) sends to the pinned GFMs N0 (``control.pinned``,
default every GFM).

Assumption 2 (paper, asm:topology): the subgraph of SCADA and the GFMs contains a spanning tree
rooted at SCADA (SCADA -> pinned GFMs, then GFM -> GFM links), and every GFL is reached by a
directed path from at least one GFM (through any nodes). :func:`check_assumption2` raises
:class:`ConfigError` naming ``comm.edges`` and the first unreachable DG.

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
its own: it never moves toward its neighbours, and consensus is impossible. That is an error
(:class:`ConfigError`). A node with F < in-degree < 2F + 1 can still be left with no neighbour
(when its neighbours' values straddle its own), and a graph that is not (2F + 1)-robust loses
W-MSR's guarantee: those only weaken the protocol (unit tests and ablations use them on purpose),
so they are warnings, each naming the nodes and degrees or the robustness. The robustness is
checked for N <= MAX_BRUTE_FORCE_NODES (the brute force), not beyond.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rhpc_env.errors import ConfigError

if TYPE_CHECKING:
    from rhpc_env.config import ScenarioConfig

MAX_BRUTE_FORCE_NODES = 12


@dataclass(frozen=True, eq=False)
class CommGraph:
    """The DG communication graph.

    names (N,) DG names; adj (N, N) bool receiver x sender; pinned, is_gfm (N,) bool; edges: the
    directed links as (sender, receiver) index pairs, sorted (both directions of an undirected
    config edge).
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


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


def adjacency(
    names: tuple[str, ...], edges: tuple[tuple[str, str], ...], directed: bool
) -> np.ndarray:
    """(N, N) bool receiver x sender from DG-name pairs ((sender, receiver) when directed)."""
    index = {name: k for k, name in enumerate(names)}
    adj = np.zeros((len(names), len(names)), dtype=bool)
    for k, (src, dst) in enumerate(edges):
        if src not in index or dst not in index:
            raise ConfigError(f"comm.edges[{k}]: ({src!r}, {dst!r}) must name DGs {list(names)}")
        if src == dst:
            raise ConfigError(f"comm.edges[{k}]: a link needs two different DGs")
        adj[index[dst], index[src]] = True
        if not directed:
            adj[index[src], index[dst]] = True
    return adj


def build_graph(cfg: ScenarioConfig, check: bool = True) -> CommGraph:
    """The communication graph of a scenario; with ``check`` it must satisfy Assumption 2."""
    names = tuple(dg.name for dg in cfg.dgs)
    adj = adjacency(names, cfg.comm.edges, cfg.comm.directed)
    is_gfm = np.array([dg.kind == "gfm" for dg in cfg.dgs])
    pinned_names = cfg.control.pinned
    if pinned_names is None:
        pinned = is_gfm.copy()
    else:
        pinned = np.array([name in pinned_names for name in names]) & is_gfm
    if check:
        check_assumption2(adj, is_gfm, pinned, names)
        check_connected(adj, names)
        if cfg.control.protocol == "wmsr":
            check_wmsr(adj, cfg.control.wmsr_f, names)
    receivers, senders = np.nonzero(adj)
    edges = tuple(sorted((int(j), int(i)) for i, j in zip(receivers, senders, strict=True)))
    return CommGraph(names, _frozen(adj), _frozen(pinned), _frozen(is_gfm), edges)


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
    """Raise :class:`ConfigError` (field ``comm.edges``) unless Assumption 2 holds.

    GFMs: reached from SCADA over SCADA -> pinned GFM links and GFM -> GFM links only (the
    spanning tree rooted at node 0 of the SCADA + GFM subgraph). GFLs: each reached by a directed
    path from some GFM through any DGs.
    """
    is_gfm = np.asarray(is_gfm, dtype=bool)
    pinned = np.asarray(pinned, dtype=bool) & is_gfm
    if not pinned.any():
        raise ConfigError("control.pinned: no GFM is pinned to SCADA (Assumption 2 needs one)")
    from_scada = reachable(adj, pinned, allowed=is_gfm)
    for k in np.flatnonzero(is_gfm & ~from_scada):
        raise ConfigError(
            f"comm.edges: GFM {names[k]!r} is not reachable from SCADA through the pinned GFMs "
            f"{[names[i] for i in np.flatnonzero(pinned)]} and GFM-GFM links (Assumption 2: "
            "the SCADA + GFM subgraph needs a spanning tree rooted at SCADA)"
        )
    from_gfm = reachable(adj, is_gfm)
    for k in np.flatnonzero(~is_gfm & ~from_gfm):
        raise ConfigError(
            f"comm.edges: GFL {names[k]!r} is not reachable by a directed path from any GFM "
            "(Assumption 2)"
        )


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
    """Raise :class:`ConfigError` (field ``comm.edges``) unless the DGs' graph is one component
    (its links in either direction; SCADA's pinning links do not join parts)."""
    parts = components(adj)
    if len(parts) > 1:
        listed = " and ".join(str([names[k] for k in part]) for part in parts)
        raise ConfigError(
            f"comm.edges: the communication graph falls into {len(parts)} parts, {listed}: they "
            "share nothing but SCADA's reference, so no consensus forms across them (Assumption "
            "2 holds in each part when SCADA pins a GFM there); link the parts")


def check_wmsr(adj: np.ndarray, f: int, names: tuple[str, ...]) -> None:
    """W-MSR's F against the graph (module docstring): a :class:`ConfigError` (field
    ``control.wmsr_f``) when a node has 1 <= in-degree <= F, a warning for the nodes with
    F < in-degree < 2F + 1 and one when the graph is not (2F + 1)-robust (N <= 12)."""
    if f < 1:
        return
    degree = np.asarray(adj, dtype=bool).sum(axis=1)
    listens = degree >= 1  # a node with no in-neighbour (a GFM that only SCADA feeds) trims nothing

    def listed(mask: np.ndarray) -> str:
        return ", ".join(f"{names[k]} ({degree[k]})" for k in np.flatnonzero(mask))

    deaf = listens & (degree <= f)
    if deaf.any():
        raise ConfigError(
            f"control.wmsr_f = {f}: W-MSR drops up to F = {f} neighbour values above a node's "
            f"own and F below, so a node with at most F in-neighbours drops every neighbour that "
            f"differs from it and never moves toward them; these have at most F (in-degree in "
            f"brackets): {listed(deaf)}. Allowed range is [0, {int(degree[listens].min()) - 1}] "
            "for this graph")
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
