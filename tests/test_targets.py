"""The threat model's targets (rhpc_env.cyber.targets) and the batch-row helpers
(rhpc_env.arrays) that restart members of a batched state."""

import dataclasses

import numpy as np

from rhpc_env.arrays import splice, splice_fields, spread_fields
from rhpc_env.config import build_graph, load_config
from rhpc_env.cyber.targets import draw_compromised, targets


def test_per_node_draws_that_many_incoming_graph_links_per_receiver():
    cfg = load_config("islanded")
    graph = build_graph(cfg)
    comp = draw_compromised(cfg.fdi, graph, np.random.default_rng(0))
    assert comp.shape == (cfg.n_dg, cfg.n_dg) and not (comp & ~graph.adj).any()
    want = np.minimum(cfg.fdi.per_node, graph.adj.sum(axis=1))
    np.testing.assert_array_equal(comp.sum(axis=1), want)
    again = draw_compromised(cfg.fdi, graph, np.random.default_rng(0))
    np.testing.assert_array_equal(comp, again)  # the member's own generator, nothing else


def test_fixed_links_are_sender_receiver_names_and_draw_nothing():
    cfg = load_config("islanded")
    graph = build_graph(cfg)
    src, dst = graph.names[graph.edges[0][0]], graph.names[graph.edges[0][1]]
    fdi = dataclasses.replace(cfg.fdi, links=((src, dst),))
    rng = np.random.default_rng(1)
    before = rng.bit_generator.state
    comp = draw_compromised(fdi, graph, rng)
    assert rng.bit_generator.state == before
    assert comp.sum() == 1 and comp[graph.names.index(dst), graph.names.index(src)]


def test_targets_are_the_compromised_links_of_attacked_members():
    comp = np.zeros((3, 2, 2), dtype=bool)
    comp[:, 0, 1] = True
    hit = targets(comp, np.array([True, False, True]))
    assert hit[:, 0, 1].tolist() == [True, False, True] and hit.sum() == 2


@dataclasses.dataclass
class Rows:
    a: np.ndarray
    n: int
    none: np.ndarray | None = None


def test_splice_rows_along_an_axis():
    old, fresh = np.zeros((2, 3)), np.ones((2, 1))
    out = splice(old, fresh, np.array([False, True, False]), axis=1)
    assert out[:, 1].tolist() == [1.0, 1.0] and out.sum() == 2 and not old.any()


def test_splice_and_spread_fields():
    mask = np.array([True, False, True])
    old = Rows(np.zeros((3, 2)), 4)
    small = Rows(np.arange(4.0).reshape(2, 2), 7)
    out = splice_fields(old, small, mask)
    np.testing.assert_array_equal(out.a, [[0, 1], [0, 0], [2, 3]])
    assert out.n == 7 and out.none is None and not old.a.any()
    full = spread_fields(small, mask)
    np.testing.assert_array_equal(full.a, out.a)
    assert full.n == 7 and full.none is None
