"""Secondary-control protocols: hand-worked one-step cases on 3 nodes, plus W-MSR/median checks.

3-node scenario: DG1 GFM (index 0), DG2 GFL (1), DG3 GFL (2) unless said otherwise, complete
graph, c = 0.5, pinning gain 1. GFL box of DG2/DG3 (P_DG 0.4 in [0.3, 0.5], Q_DG 0.3 in
[0, 0.35]): P in [(0.3-0.4)/0.4, (0.5-0.4)/0.4] = [-0.25, 0.25], Q in [-1, 0.05/0.3 = 1/6].
"""

import dataclasses
import math

import numpy as np
import pytest

from rhpc_env.config import scenario_from_dict
from rhpc_env.control.protocols import (
    activation,
    advance,
    neighbour_activation,
    protocol_params,
    reference_update,
    step,
)

GFL = {"kind": "gfl", "p_mw": 0.4, "p_min_mw": 0.3, "p_max_mw": 0.5,
       "q_mvar": 0.3, "q_min_mvar": 0.0, "q_max_mvar": 0.35}
GFM = {"kind": "gfm", "p_mw": 0.8, "q_mvar": 0.6}


def scenario(kinds=("gfm", "gfl", "gfl"), protocol="rhpc", renormalise=True, wmsr_f=1):
    kinds = list(kinds)
    dgs = [dict(GFM if k == "gfm" else GFL, name=f"DG{i + 1}", bus=5 + i)
           for i, k in enumerate(kinds)]
    names = [d["name"] for d in dgs]
    edges = [[a, b] for i, a in enumerate(names) for b in names[i + 1:]]
    return scenario_from_dict({
        "mode": "islanded",
        "dgs": dgs,
        "control": {"protocol": protocol, "c": 0.5, "pinning_gain": 1.0, "wmsr_f": wmsr_f,
                    "attention": {"renormalise": renormalise}},
        "comm": {"edges": edges},
    })


def params_for(cfg):
    n = cfg.n_dg
    adj = ~np.eye(n, dtype=bool)
    p = np.array([dg.p_mw for dg in cfg.dgs])
    q = np.array([dg.q_mvar for dg in cfg.dgs])
    return protocol_params(cfg, adj, p, q)


def run_step(params, x, recv=None, scores=None, ref=(0.0, 0.0), s=None, active=None):
    x = np.asarray(x, dtype=float)[None]
    n = x.shape[1]
    if recv is None:
        recv = np.broadcast_to(x[:, None, :, :], (1, n, n, 2)).copy()
    if scores is None:
        scores = np.zeros((1, n, n))
    if active is None:
        active = neighbour_activation(activation(x, params), params.adj)
    s = x if s is None else np.asarray(s, dtype=float)[None]
    out, w = step(params, x, s, recv, scores, active, np.asarray(ref, dtype=float)[None])
    return out[0], w[0]


def test_params_box_and_pinning():
    params = params_for(scenario())
    np.testing.assert_allclose(params.lo[1], [-0.25, -1.0])
    np.testing.assert_allclose(params.hi[1], [0.25, 1 / 6])
    assert np.all(np.isinf(params.lo[0])) and np.all(np.isinf(params.hi[0]))
    np.testing.assert_array_equal(params.b, [1.0, 0.0, 0.0])
    # the base passed in (not the table) sets the box: P_DG = 0.45 ->
    # [(0.3-0.45)/0.45, (0.5-0.45)/0.45] = [-1/3, 1/9]
    cfg = scenario()
    p = protocol_params(cfg, params.adj, np.array([0.8, 0.45, 0.4]), np.array([0.6, 0.3, 0.3]))
    np.testing.assert_allclose([p.lo[1, 0], p.hi[1, 0]], [-1 / 3, 1 / 9])


def test_rhpc_gfl_uniform_and_attention_weights():
    params = params_for(scenario())
    # node 1 (GFL): neighbours 0, 2 with x = 0.1, 0.2 (P), 0 (Q); scores 0 -> weights 1/2.
    # P: 0.5 * 0 + 0.5 * (0.1 + 0.2) / 2 = 0.075; Q: 0.
    x = [[0.1, 0.0], [0.0, 0.0], [0.2, 0.0]]
    out, w = run_step(params, x)
    np.testing.assert_allclose(out[1], [0.075, 0.0])
    np.testing.assert_allclose(w[1, :, 0], [0.5, 0.0, 0.5])
    # scores s_10 = 0, s_12 = -ln 3 -> a = (3/4, 1/4); x_1 = 0.02:
    # P: 0.5 * 0.02 + 0.5 * (0.75 * 0.1 + 0.25 * 0.2) = 0.01 + 0.0625 = 0.0725
    x = [[0.1, 0.0], [0.02, 0.0], [0.2, 0.0]]
    scores = np.zeros((1, 3, 3))
    scores[0, 1, 2] = -math.log(3.0)
    out, w = run_step(params, x, scores=scores)
    np.testing.assert_allclose(out[1], [0.0725, 0.0])
    np.testing.assert_allclose(w[1, :, 1], [0.75, 0.0, 0.25])


def test_rhpc_gfl_projection_clips():
    params = params_for(scenario())
    # neighbours P = 1.0, 0.8 -> 0.5 * 0.9 = 0.45 > hi 0.25 -> 0.25;
    # neighbours Q = -3, -3 -> 0.5 * -3 = -1.5 < lo -1 -> -1.
    x = [[1.0, -3.0], [0.0, 0.0], [0.8, -3.0]]
    out, _ = run_step(params, x)
    np.testing.assert_allclose(out[1], [0.25, -1.0])


def test_activation_flags_boundary():
    params = params_for(scenario())
    x = np.array([[[5.0, 5.0], [0.25, 0.0], [0.1, -1.0 + 1e-7]]])
    act = activation(x, params)
    # GFM always 1; DG2 P at hi -> 0; DG3 Q within tol of lo -> 0
    np.testing.assert_array_equal(act[0], [[1, 1], [0, 1], [1, 0]])


def gfm_case():
    # node 0 (GFM, pinned, b = 1): x0 = (0.2, 0); neighbour 1 (GFL) saturated in P at 0.25
    # (inactive in P, active in Q), x1 = (0.25, 0); neighbour 2 active, x2 = (0.1, 0.05);
    # ref = (0.3, 0.1); scores 0.
    return [[0.2, 0.0], [0.25, 0.0], [0.1, 0.05]], (0.3, 0.1)


def test_rhpc_gfm_renormalised():
    params = params_for(scenario())
    x, ref = gfm_case()
    out, w = run_step(params, x, ref=ref)
    # P: only node 2 active -> term 0.1; 0.5*0.2 + 0.5*0.1 + 0.5*1*(0.3-0.2) = 0.2
    # Q: both active, 1/2 each -> 0.025; 0.5*0 + 0.5*0.025 + 0.5*(0.1-0) = 0.0625
    np.testing.assert_allclose(out[0], [0.2, 0.0625])
    np.testing.assert_allclose(w[0, :, 0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(w[0].sum(axis=0), [1.0, 1.0])


def test_rhpc_gfm_literal():
    params = params_for(scenario(renormalise=False))
    x, ref = gfm_case()
    out, w = run_step(params, x, ref=ref)
    # P: softmax over both (1/2, 1/2) times A^ac (0, 1) -> 0.5 * 0.1 = 0.05;
    # 0.1 + 0.5*0.05 + 0.05 = 0.175. Q as renormalised: 0.0625.
    np.testing.assert_allclose(out[0], [0.175, 0.0625])
    np.testing.assert_allclose(w[0, :, 0], [0.0, 0.0, 0.5])


@pytest.mark.parametrize("renormalise", [True, False])
def test_rhpc_gfm_no_active_neighbour_uses_own_state(renormalise):
    params = params_for(scenario(renormalise=renormalise))
    # both GFLs on the P boundary (0.25 and -0.25): the P term is x0 = 0.2 itself;
    # 0.5*0.2 + 0.5*0.2 + 0.5*(0.3-0.2) = 0.25
    x = [[0.2, 0.0], [0.25, 0.0], [-0.25, 0.0]]
    out, _ = run_step(params, x, ref=(0.3, 0.0))
    assert out[0, 0] == pytest.approx(0.25)


def test_reference_update_both_modes():
    pinned = np.array([True, False, True])
    x = np.array([[[0.2, 0.1], [9.0, 9.0], [0.4, -0.1]]] * 2)
    x_pcc = np.array([[np.nan, np.nan], [0.6, 0.3]])
    ref = reference_update(x, x_pcc, np.array([0, 1]), pinned)
    # islanded (A_pcc = 0): mean of pinned = ((0.2+0.4)/2, (0.1-0.1)/2) = (0.3, 0.0)
    # grid-connected (A_pcc = 1): ((0.2+0.4+0.6)/3, (0.1-0.1+0.3)/3) = (0.4, 0.1)
    np.testing.assert_allclose(ref, [[0.3, 0.0], [0.4, 0.1]])


def test_wmsr_trims_outlier_three_nodes():
    params = params_for(scenario(protocol="wmsr"))
    # node 1 (GFL), x1 = 0: neighbours P = 0.1 and 100 (outlier), both above -> drop the
    # largest (F = 1), keep 0.1 -> 0.5*0 + 0.5*0.1 = 0.05.
    # Q: neighbours -0.2 (below) and 0.4 (above): both dropped, none left -> term = x1 = 0 -> 0.
    x = [[0.1, -0.2], [0.0, 0.0], [100.0, 0.4]]
    out, w = run_step(params, x)
    np.testing.assert_allclose(out[1], [0.05, 0.0])
    np.testing.assert_allclose(w[1, :, 0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(w[1, :, 1], [0.0, 0.0, 0.0])


def test_wmsr_and_median_five_nodes():
    cfg_w = scenario(kinds=("gfl", "gfm", "gfm", "gfm", "gfm"), protocol="wmsr")
    cfg_m = scenario(kinds=("gfl", "gfm", "gfm", "gfm", "gfm"), protocol="median")
    # node 0 (GFL) x0 = 0; neighbours P = 5, 0.2, 0.1, -3.
    # W-MSR F = 1: drop 5 and -3, mean(0.2, 0.1) = 0.15 -> 0.5 * 0.15 = 0.075
    # median: sorted (-3, 0.1, 0.2, 5) -> (0.1 + 0.2)/2 = 0.15 -> 0.075
    # Q: neighbours 0.1, 0.1, 0.1, 0.1, all equal -> 0.5 * 0.1 = 0.05 for both rules
    x = [[0.0, 0.0], [5.0, 0.1], [0.2, 0.1], [0.1, 0.1], [-3.0, 0.1]]
    for cfg in (cfg_w, cfg_m):
        out, _ = run_step(params_for(cfg), x)
        np.testing.assert_allclose(out[0], [0.075, 0.05])


def test_median_three_nodes_and_odd_count():
    params = params_for(scenario(protocol="median"))
    # node 1: two neighbours 0.1, 0.2 -> median 0.15 -> 0.075 (P)
    out, w = run_step(params, [[0.1, 0.0], [0.0, 0.0], [0.2, 0.0]])
    assert out[1, 0] == pytest.approx(0.075)
    np.testing.assert_allclose(w[1, :, 0], [0.5, 0.0, 0.5])
    # GFM node 0 with DG2 saturated in P: candidate only DG3 (0.1) -> median 0.1
    # 0.5*0.2 + 0.5*0.1 + 0.5*(0.3-0.2) = 0.2
    x, ref = gfm_case()
    out, _ = run_step(params, x, ref=ref)
    assert out[0, 0] == pytest.approx(0.2)


def _reference_wmsr(vals, xi, f):
    above = sorted(v for v in vals if v > xi)
    below = sorted(v for v in vals if v < xi)
    equal = [v for v in vals if v == xi]
    kept = above[: max(len(above) - f, 0)] + below[min(f, len(below)):] + equal
    return float(np.mean(kept)) if kept else xi


def test_wmsr_median_match_loop_reference():
    rng = np.random.default_rng(0)
    n = 6
    for kind in ("wmsr", "median"):
        for f in (0, 1, 2):
            cfg = scenario(kinds=("gfl",) + ("gfm",) * (n - 1), protocol=kind, wmsr_f=f)
            params = params_for(cfg)
            b = 8
            x = np.round(rng.normal(0, 1, (b, n, 2)), 1) * 0.1
            recv = np.round(rng.normal(0, 1, (b, n, n, 2)), 1)
            active = np.ones((b, n, n, 2))
            out, _ = step(params, x, x, recv, np.zeros((b, n, n)), active, np.zeros((b, 2)))
            for bb in range(b):
                for m in range(2):
                    vals = [recv[bb, 0, j, m] for j in range(1, n)]
                    xi = x[bb, 0, m]
                    term = _reference_wmsr(vals, xi, f) if kind == "wmsr" else np.median(vals)
                    expect = np.clip(0.5 * xi + 0.5 * term, params.lo[0, m], params.hi[0, m])
                    assert out[bb, 0, m] == pytest.approx(expect), (kind, f, bb, m)


def test_traditional_winds_up_rhpc_stays_in_box():
    # node 1 (GFL) with both neighbours holding P = 1.0; its physical output is clipped to
    # hi = 0.25. Traditional: s += 0.5 * (1.0 - 0.25) each step after saturation -> past hi.
    # RHPC: s = clip(0.5 * 0.25 + 0.5 * 1.0) = 0.25 every step.
    trad = params_for(scenario(protocol="traditional"))
    rhpc = params_for(scenario())
    assert np.all(activation(np.full((1, 3, 2), 0.25), trad) == 1.0)
    for params in (trad, rhpc):
        s = np.zeros((1, 3, 2))
        for _ in range(10):
            x = s.copy()
            x[:, 1:] = np.clip(s[:, 1:], params.lo[1:], params.hi[1:])  # physical saturation
            x[:, 0] = [1.0, 0.0]
            x[:, 2] = [1.0, 0.0]
            recv = np.broadcast_to(x[:, None], (1, 3, 3, 2)).copy()
            act = neighbour_activation(activation(x, params), params.adj)
            s_next, _ = step(params, x, s, recv, np.zeros((1, 3, 3)), act, np.zeros((1, 2)))
            s[:, 1] = s_next[:, 1]
        if params.kind == "traditional":
            assert s[0, 1, 0] > params.hi[1, 0] + 2.0  # 0.5 + 9 * 0.375 = 3.875 after 10 steps
        else:
            assert s[0, 1, 0] == pytest.approx(params.hi[1, 0])


@pytest.mark.parametrize("kind", ["rhpc", "traditional", "wmsr", "median"])
@pytest.mark.parametrize("inj", [1e12, np.inf, -np.inf])
def test_every_protocol_finite_under_huge_injection(kind, inj):
    params = params_for(scenario(protocol=kind))
    x = np.zeros((1, 3, 2))
    recv = np.zeros((1, 3, 3, 2))
    recv[0, 0, 1] = inj
    recv[0, 1, 1] = np.nan  # off adj (diagonal): must be ignored
    act = np.ones((1, 3, 3, 2))
    act[0, 2, 2] = np.nan
    out, w = step(params, x, x, recv, np.zeros((1, 3, 3)), act, np.zeros((1, 2)))
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(w))
    assert np.all(out[0, 1:] == 0.0)  # nodes untouched by the injection stay at 0


@pytest.mark.parametrize("kind", ["rhpc", "traditional", "wmsr", "median"])
def test_advance_is_step_reference_and_activation_in_one_call(kind):
    """protocols.advance (the simulator's one call) gives exactly what step, reference_update
    and activation give apart, for every kind, on random inputs with some GFLs on their box."""
    rng = np.random.default_rng(5)
    cfg = scenario(kinds=("gfm", "gfl", "gfl", "gfm", "gfl"), protocol=kind)
    params = params_for(cfg)
    b, n = 4, cfg.n_dg
    x = rng.normal(0, 0.3, (b, n, 2))
    s = rng.normal(0, 0.3, (b, n, 2))
    recv = rng.normal(0, 0.5, (b, n, n, 2))
    scores = rng.normal(0, 1, (b, n, n))
    active = (rng.random((b, n, n, 2)) < 0.7).astype(float)
    ref = rng.normal(0, 0.2, (b, 2))
    x_pcc = rng.normal(0, 0.2, (b, 2))
    a_pcc = np.array([1.0, 0.0, 1.0, 0.0])
    s_next, weights, ref_next, act = advance(params, x, s, recv, scores, active, ref, x_pcc,
                                             a_pcc)
    want_s, want_w = step(params, x, s, recv, scores, active, ref)
    np.testing.assert_array_equal(s_next, want_s)
    np.testing.assert_array_equal(weights, want_w)
    np.testing.assert_array_equal(ref_next, reference_update(x, x_pcc, a_pcc, params.pinned))
    np.testing.assert_array_equal(act, activation(s_next, params))
    if kind != "traditional":
        assert (act == 0).any()  # some GFL on its box: the flags are not trivially all ones


def test_advance_needs_a_pinned_gfm():
    """An empty N0 (no config gives one: only a hand-built ProtocolParams) is refused."""
    params = dataclasses.replace(params_for(scenario()), pinned=np.zeros(3, dtype=bool))
    x = np.zeros((1, 3, 2))
    with pytest.raises(ValueError, match="pinned set N0 is empty"):
        advance(params, x, x, np.zeros((1, 3, 3, 2)), np.zeros((1, 3, 3)),
                np.ones((1, 3, 3, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1))
