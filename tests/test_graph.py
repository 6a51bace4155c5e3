"""Communication graph: construction from plain arguments (no config import) and from a
scenario, Assumption 2 and r-robustness."""

import ast
import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

import rhpc_env.cyber.graph
from rhpc_env.config import ConfigError, build_graph, load_config
from rhpc_env.cyber.graph import check_assumption2, comm_graph, r_robustness


def with_comm(cfg, **changes):
    return cfg.replace(comm=dataclasses.replace(cfg.comm, **changes))


def test_default_graph_passes_assumption2_and_is_3_robust(scenario):
    g = build_graph(scenario)
    assert g.names == ("DG1", "DG2", "DG3", "DG4", "DG5")
    assert g.adj.sum() == 18 and np.array_equal(g.adj, g.adj.T)  # 9 undirected edges
    assert not g.adj[1, 4] and not g.adj[4, 1]  # DG2-DG5 is the one missing pair
    np.testing.assert_array_equal(g.pinned, [True, False, True, False, False])
    assert r_robustness(g.adj) == 3


def test_isolated_gfl_raises_naming_it():
    cfg = load_config("islanded")
    edges = tuple(e for e in cfg.comm.edges if "DG5" not in e)
    with pytest.raises(ConfigError, match=r"comm\.edges must be links that reach every GFL .*, "
                                          r"got GFL 'DG5' unreachable"):
        build_graph(with_comm(cfg, edges=edges))


def test_directed_edges_and_gfl_reachability():
    cfg = load_config("islanded")
    # DG1 -> DG2 -> DG4, DG3 -> DG5, DG1 <-> DG3: all reachable
    ok = (("DG1", "DG2"), ("DG2", "DG4"), ("DG3", "DG5"), ("DG1", "DG3"), ("DG3", "DG1"))
    g = build_graph(with_comm(cfg, edges=ok, directed=True))
    assert g.adj[1, 0] and not g.adj[0, 1]  # DG2 receives from DG1, not the reverse
    assert (0, 1) in g.edges and (1, 0) not in g.edges
    # reversing DG2 -> DG4 leaves DG4 with no incoming path from a GFM
    bad = (("DG1", "DG2"), ("DG4", "DG2"), ("DG3", "DG5"), ("DG1", "DG3"))
    with pytest.raises(ConfigError, match="DG4"):
        build_graph(with_comm(cfg, edges=bad, directed=True))


def test_gfm_unreachable_from_scada():
    cfg = load_config("islanded")
    cfg = cfg.replace(control=dataclasses.replace(cfg.control, pinned=("DG1",)))
    # DG3 only talks to GFLs: no SCADA -> DG1 -> DG3 chain over GFM links
    edges = (("DG1", "DG2"), ("DG2", "DG3"), ("DG3", "DG4"), ("DG4", "DG5"))
    with pytest.raises(ConfigError, match=r"comm\.edges must be links that reach every GFM .*, "
                                          r"got GFM 'DG3' unreachable"):
        build_graph(with_comm(cfg, edges=edges))
    # with a DG1-DG3 link it holds
    build_graph(with_comm(cfg, edges=edges + (("DG1", "DG3"),)))


def test_check_assumption2_direct():
    adj = np.zeros((3, 3), bool)
    adj[1, 0] = True  # 0 -> 1
    names = ("A", "B", "C")
    is_gfm = np.array([True, False, False])
    with pytest.raises(ConfigError, match="'C'"):
        check_assumption2(adj, is_gfm, is_gfm, names)
    adj[2, 1] = True  # 1 -> 2: C reached through the GFL B
    check_assumption2(adj, is_gfm, is_gfm, names)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7])
def test_complete_graph_robustness(n):
    assert r_robustness(~np.eye(n, dtype=bool)) == math.ceil(n / 2)


@pytest.mark.parametrize("n", [2, 4, 6])
def test_path_graph_is_1_robust(n):
    adj = np.zeros((n, n), bool)
    for i in range(n - 1):
        adj[i, i + 1] = adj[i + 1, i] = True
    assert r_robustness(adj) == 1


def test_disconnected_graph_is_0_robust_and_ring_is_1_robust():
    adj = np.zeros((4, 4), bool)
    adj[0, 1] = adj[1, 0] = adj[2, 3] = adj[3, 2] = True
    assert r_robustness(adj) == 0
    ring = np.zeros((5, 5), bool)
    for i in range(5):
        ring[i, (i + 1) % 5] = ring[(i + 1) % 5, i] = True
    # S1 = {0, 1}, S2 = {2, 3, 4}: every node has at most one neighbour outside its set
    assert r_robustness(ring) == 1


# Issue 18: a graph in two parts (each pinned to SCADA: Assumption 2 holds in each) and a W-MSR
# F larger than the in-degrees were accepted without a word.

TWO_PARTS = (("DG1", "DG2"), ("DG3", "DG4"), ("DG4", "DG5"))


def with_wmsr(cfg, f, protocol="wmsr"):
    return cfg.replace(control=dataclasses.replace(cfg.control, protocol=protocol, wmsr_f=f))


def test_graph_in_two_parts_pinned_by_scada_is_an_error():
    from rhpc_env.cyber.graph import components
    from rhpc_env.envs.core import RHPCCore

    cfg = load_config("islanded")
    bad = dataclasses.replace(cfg, comm=dataclasses.replace(cfg.comm, edges=TWO_PARTS))
    g = build_graph(bad, check=False)
    check_assumption2(g.adj, g.is_gfm, g.pinned, g.names)  # holds in each part
    assert components(g.adj) == [(0, 1), (2, 3, 4)]
    message = (r"comm\.edges must be links that join the DGs into one graph .*, got 2 parts, "
               r"\['DG1', 'DG2'\] and \['DG3', 'DG4', 'DG5'\]")
    with pytest.raises(ConfigError, match=message):
        build_graph(bad)
    with pytest.raises(ConfigError, match=message):  # at load (replace validates)
        with_comm(cfg, edges=TWO_PARTS)
    with pytest.raises(ConfigError, match=message):  # an unvalidated config given to an env
        RHPCCore(bad, 1)
    # one directed link joins the parts (directions are ignored for connectivity)
    build_graph(with_comm(cfg, edges=TWO_PARTS + (("DG2", "DG3"),)))


def test_wmsr_f_that_the_in_degrees_cannot_carry_is_an_error():
    cfg = load_config("islanded")  # in-degrees DG1 4, DG2 3, DG3 4, DG4 4, DG5 3; 3-robust
    with pytest.raises(ConfigError, match=r"control\.wmsr_f must be an integer in \[0, 2\] for "
                                          r"this graph \(W-MSR drops up to F .* with F = 3 .*: "
                                          r"DG2 \(3\), DG5 \(3\)\), got int 3"):
        with_wmsr(cfg, 3)
    with_wmsr(cfg, 3, protocol="rhpc")  # F is W-MSR's only


def test_wmsr_f_that_weakens_the_guarantee_is_a_warning():
    cfg = load_config("islanded")
    with pytest.warns(UserWarning) as caught:
        with_wmsr(cfg, 2)
    messages = [str(w.message) for w in caught]
    assert any("fewer than 2F + 1 = 5 in-neighbours" in m and "DG1 (4), DG2 (3)" in m
               for m in messages), messages
    assert any("the communication graph is 3-robust, not (2F + 1) = 5-robust" in m
               for m in messages), messages
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with_wmsr(cfg, 1)  # the packaged graph is 3-robust: F = 1 keeps the guarantee
        with_wmsr(cfg, 0)


def test_graph_from_plain_arguments_is_the_scenario_graph(scenario):
    """comm_graph takes names, kinds, edges, pins and F; build_graph adapts a scenario to it."""
    g = build_graph(scenario)
    plain = comm_graph([dg.name for dg in scenario.dgs], [dg.kind == "gfm" for dg in scenario.dgs],
                       scenario.comm.edges)
    assert plain.names == g.names and plain.edges == g.edges
    for a, b in ((plain.adj, g.adj), (plain.pinned, g.pinned), (plain.is_gfm, g.is_gfm)):
        np.testing.assert_array_equal(a, b)
        assert not a.flags.writeable
    pinned = comm_graph(g.names, g.is_gfm, scenario.comm.edges, pinned=("DG3",))
    np.testing.assert_array_equal(pinned.pinned, [False, False, True, False, False])
    with pytest.raises(ConfigError, match=r"control\.pinned must be names of GFMs, at least one"):
        comm_graph(g.names, g.is_gfm, scenario.comm.edges, pinned=("DG2",))  # a GFL: no pin
    with pytest.raises(ConfigError, match=r"comm\.edges\[1\] must be a pair of two different "
                                          r"DGs, each one of \['DG1', .*\], got tuple "
                                          r"\('DG2', 'DG2'\)"):
        comm_graph(g.names, g.is_gfm, (("DG1", "DG2"), ("DG2", "DG2")))
    with pytest.raises(ConfigError, match=r"control\.wmsr_f must be an integer in \[0, 2\]"):
        comm_graph(g.names, g.is_gfm, scenario.comm.edges, wmsr_f=3)
    comm_graph(g.names, g.is_gfm, scenario.comm.edges, wmsr_f=3, check=False)


def test_the_graph_module_imports_no_configuration():
    """cyber/graph.py takes plain arguments: not even a type-only import of rhpc_env.config."""
    tree = ast.parse(Path(rhpc_env.cyber.graph.__file__).read_text())
    named = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
             for alias in node.names}
    named |= {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not any(name.startswith("rhpc_env.config") for name in named), named
