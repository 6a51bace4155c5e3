"""The fast power flow against pandapower's runpp, power balance, and non-convergence."""

import numpy as np
import pytest

from rhpc_env.grid.powerflow import build_feeder, solve
from rhpc_env.lab.pandapower_reference import compare_with_pandapower, random_operating_points

N_POINTS = 200


def test_agrees_with_pandapower_on_random_points(scenario):
    feeder = build_feeder(scenario)
    rng = np.random.default_rng(1234)
    pl, ql, ps, qs = random_operating_points(
        scenario, feeder.base_p_load_mw, feeder.base_q_load_mvar, N_POINTS, rng
    )
    ours = solve(feeder, pl, ql, ps, qs)
    assert ours.converged.all()
    dv, dp = compare_with_pandapower(scenario, pl, ql, ps, qs, ours)
    assert dv.max() <= 1e-6, f"max |V| error {dv.max():.3g} pu"
    assert dp.max() <= 1e-6, f"max slack P error {dp.max():.3g} MW"


def test_a_row_solves_to_the_same_bits_alone_and_in_any_batch(scenario):
    """One compiled loop for every batch size: each row is iterated to its own convergence,
    so its voltages and powers do not depend on the batch it is solved in, cold or warm."""
    feeder = build_feeder(scenario)
    rng = np.random.default_rng(7)
    n = 48
    pl, ql, ps, qs = random_operating_points(
        scenario, feeder.base_p_load_mw, feeder.base_q_load_mvar, n, rng
    )
    batch = solve(feeder, pl, ql, ps, qs)
    warm = solve(feeder, pl * 1.01, ql, ps, qs, v_start=batch.v_complex)
    for row in (0, 5, n - 1):
        one = slice(row, row + 1)
        single = solve(feeder, pl[one], ql[one], ps[one], qs[one])
        single_warm = solve(feeder, pl[one] * 1.01, ql[one], ps[one], qs[one],
                            v_start=single.v_complex)
        for got, want in ((single, batch), (single_warm, warm)):
            np.testing.assert_array_equal(got.v_complex[0], want.v_complex[row])
            np.testing.assert_array_equal(got.p_dg_mw[0], want.p_dg_mw[row])
            np.testing.assert_array_equal(got.q_dg_mvar[0], want.q_dg_mvar[row])


def test_z_bus_is_the_inverse_of_y_ll(scenario):
    """The compiled Gauss-Jordan Z_LL (no LAPACK: its rounding depends on the BLAS kernel)
    inverts Y_LL to 1e-12, and the no-load voltages solve Y_LL V_nl = -Y_Ls V_s."""
    feeder = build_feeder(scenario)
    pq, s = feeder.pq_buses, feeder.slack_bus
    y_ll = feeder.ybus[np.ix_(pq, pq)]
    z = feeder.z_ext[:, :-1].T
    np.testing.assert_allclose(z @ y_ll, np.eye(len(pq)), atol=1e-12)
    v_nl = feeder.v_nl_ext[:-1]
    np.testing.assert_allclose(y_ll @ v_nl, -feeder.ybus[pq, s] * feeder.v_slack, atol=1e-10)


def test_power_balance_every_point(scenario):
    feeder = build_feeder(scenario)
    rng = np.random.default_rng(3)
    pl, ql, ps, qs = random_operating_points(
        scenario, feeder.base_p_load_mw, feeder.base_q_load_mvar, 500, rng
    )
    r = solve(feeder, pl, ql, ps, qs)
    supplied = r.p_dg_mw.sum(-1) + r.p_pcc_mw
    demanded = r.p_load_mw.sum(-1) + r.p_loss_mw
    assert np.abs(supplied - demanded).max() <= 1e-6
    q_supplied = r.q_dg_mvar.sum(-1) + r.q_pcc_mvar
    assert np.abs(q_supplied - r.q_load_mvar.sum(-1) - r.q_loss_mvar).max() <= 1e-6


def test_islanded_gfms_share_mismatch_by_droop(feeders):
    feeder = feeders["islanded"]
    rng = np.random.default_rng(5)
    from rhpc_env.config import load_config

    cfg = load_config("islanded")
    pl, ql, ps, qs = random_operating_points(
        cfg, feeder.base_p_load_mw, feeder.base_q_load_mvar, 50, rng
    )
    r = solve(feeder, pl, ql, ps, qs)
    gfm = np.flatnonzero(feeder.is_gfm)
    share = (r.p_dg_mw - ps)[:, gfm]
    np.testing.assert_allclose(share, r.mismatch_p_mw[:, None] * feeder.share_p[gfm], atol=1e-7)
    gfl = np.flatnonzero(~feeder.is_gfm)
    np.testing.assert_allclose(r.p_dg_mw[:, gfl], ps[:, gfl])
    # Delta f = -m_P / sum(1/m_p): a positive mismatch (under-supply) lowers the frequency.
    np.testing.assert_allclose(
        r.freq_dev_hz, -r.mismatch_p_mw / feeder.inv_droop_sum_mw_per_hz, rtol=1e-12
    )
    assert r.p_pcc_mw == pytest.approx(np.zeros(50))


def test_grid_connected_pcc_takes_mismatch(feeders):
    feeder = feeders["grid_connected"]
    pl = feeder.base_p_load_mw[None] * 1.2
    ql = feeder.base_q_load_mvar[None]
    ps = np.array([[0.8, 0.4, 0.8, 0.4, 0.4]])
    qs = np.array([[0.6, 0.3, 0.6, 0.3, 0.3]])
    r = solve(feeder, pl, ql, ps, qs)
    np.testing.assert_allclose(r.p_dg_mw, ps)
    assert r.p_pcc_mw[0] == pytest.approx(pl.sum() + r.p_loss_mw[0] - ps.sum(), abs=1e-9)
    assert r.freq_dev_hz[0] == 0.0


def test_non_convergence_is_a_flag_not_an_exception(scenario):
    feeder = build_feeder(scenario)
    pl = np.stack([feeder.base_p_load_mw, feeder.base_p_load_mw * 60.0])  # row 1: collapse
    ql = np.stack([feeder.base_q_load_mvar, feeder.base_q_load_mvar * 60.0])
    ps = np.tile([dg.p_mw for dg in scenario.dgs], (2, 1))
    qs = np.tile([dg.q_mvar for dg in scenario.dgs], (2, 1))
    r = solve(feeder, pl, ql, ps, qs)
    assert r.converged.tolist() == [True, False]


def test_warm_start_needs_fewer_iterations(scenario):
    feeder = build_feeder(scenario)
    pl, ql = feeder.base_p_load_mw[None], feeder.base_q_load_mvar[None]
    ps = np.array([[dg.p_mw for dg in scenario.dgs]])
    qs = np.array([[dg.q_mvar for dg in scenario.dgs]])
    cold = solve(feeder, pl, ql, ps, qs)
    warm = solve(feeder, pl * 1.001, ql * 1.001, ps, qs, v_start=cold.v_complex)
    assert warm.converged[0] and warm.iterations < cold.iterations


def test_the_powerflow_benchmark_refuses_fewer_points_than_one_batch(capsys):
    """``bench powerflow --points N`` times batches of 256: fewer points is a clear usage error
    (argparse's status 2, naming the flag and its range), not a division by zero."""
    from rhpc_env.lab import bench

    with pytest.raises(SystemExit) as caught:
        bench.main(["powerflow", "--points", "10"])
    assert caught.value.code == 2
    assert f"--points must be an integer >= {bench.BATCH}" in capsys.readouterr().err
