"""Network factory, tertiary dispatch and load profiles."""

import dataclasses

import numpy as np
import pytest

from rhpc_env.config import ConfigError, LoadConfig, OUConfig, load_config
from rhpc_env.grid.dispatch import DispatchError, dispatch
from rhpc_env.grid.loads import LoadProfile, spread
from rhpc_env.grid.network import make_net
from rhpc_env.grid.powerflow import build_feeder


def with_tertiary(cfg, **changes):
    return dataclasses.replace(cfg, tertiary=dataclasses.replace(cfg.tertiary, **changes))


def test_network_grid_connected():
    cfg = load_config("grid_connected")
    net = make_net(cfg)
    assert len(net.bus) == 33 and net.line.in_service.sum() == 32  # five tie lines open
    assert net.ext_grid.bus.tolist() == [0] and net.ext_grid.name.iloc[0] == "PCC"
    assert net.sgen.bus.tolist() == [5, 12, 24, 17, 32]
    assert net.sgen.type.tolist() == ["GFM", "GFL", "GFM", "GFL", "GFL"]
    assert net.load.p_mw.sum() == pytest.approx(3.715)


def test_network_islanded_has_no_pcc():
    cfg = load_config("islanded")
    net = make_net(cfg)
    assert 0 not in net.ext_grid.bus.tolist()
    assert net.ext_grid.bus.tolist() == [5]  # the reference GFM's voltage source
    assert net.load.p_mw.sum() == pytest.approx(3.715 * cfg.network.load_scale)


def test_network_is_fresh_each_call():
    cfg = load_config("islanded")
    a, b = make_net(cfg), make_net(cfg)
    a.load["p_mw"] *= 2
    assert b.load.p_mw.sum() == pytest.approx(3.715 * cfg.network.load_scale)


def test_table_dispatch_grid_connected_schedules_pcc():
    cfg = load_config("grid_connected")
    d = dispatch(cfg)
    np.testing.assert_allclose(d.p_dg_mw, [0.8, 0.4, 0.8, 0.4, 0.4])
    # PCC covers forecast load + losses - DG total (3.715 MW load, losses about 0.02 MW)
    assert 3.715 - 2.8 < d.p_pcc_mw < 3.715 - 2.8 + 0.1


def test_table_dispatch_islanded_balances_without_pcc():
    cfg = load_config("islanded")
    feeder = build_feeder(cfg)
    d = dispatch(cfg, feeder)
    assert d.p_pcc_mw == 0.0
    gfl = ~feeder.is_gfm
    np.testing.assert_allclose(d.p_dg_mw[gfl], [0.4, 0.4, 0.4])
    losses_upper = 0.1
    total = d.p_dg_mw.sum()
    assert feeder.base_p_load_mw.sum() < total < feeder.base_p_load_mw.sum() + losses_upper


@pytest.mark.parametrize("mode", ["grid_connected", "islanded"])
def test_opf_dispatch_respects_limits(mode):
    cfg = with_tertiary(load_config(mode), method="opf")
    d = dispatch(cfg)
    for i, dg in enumerate(cfg.dgs):
        lo, hi = dg.p_limits
        assert lo - 1e-6 <= d.p_dg_mw[i] <= hi + 1e-6
    if mode == "islanded":
        assert d.p_pcc_mw == 0.0
        assert d.p_dg_mw.sum() > load_config(mode).network.load_scale * 3.715


def test_infeasible_opf_is_a_clear_error():
    cfg = with_tertiary(load_config("islanded"), method="opf")
    capped = tuple(
        dataclasses.replace(dg, p_min_mw=0.0, p_max_mw=0.9) if dg.kind == "gfm" else dg
        for dg in cfg.dgs
    )
    cfg = dataclasses.replace(cfg, dgs=capped)
    with pytest.raises(DispatchError, match="infeasible"):
        dispatch(cfg, p_load_mw=build_feeder(cfg).base_p_load_mw * 2.0)


def test_dispatch_base_below_min_base_is_an_error():
    cfg = load_config("islanded")
    # GFLs supply 1.2 MW of a 1.3 MW load: each GFM's base comes out near 0.05 MW < 0.25.
    cfg = dataclasses.replace(
        cfg, min_base=0.25, network=dataclasses.replace(cfg.network, load_scale=0.35)
    )
    with pytest.raises(DispatchError, match="min_base"):
        dispatch(cfg)


def test_ramp_profile_interpolates_and_holds():
    cfg = load_config("grid_connected")
    path = LoadProfile(cfg.load, cfg.dt_s).sample(700, np.random.default_rng(0))
    assert path.shape == (701, 2)
    assert path[0].tolist() == [0.0, 0.0]
    assert path[300, 0] == pytest.approx(1.3)  # t = 3 s on the plateau
    assert path[175, 0] == pytest.approx(0.6 + 0.7 * 0.5)  # halfway up the 1.5 s - 2 s ramp
    assert path[-1, 0] == pytest.approx(0.4)  # held after the last breakpoint


def test_ou_profile_is_seeded_and_rate_bounded():
    load = LoadConfig(profile="ou", ou=OUConfig(sigma_p_mw=2.0, max_step_p_mw=0.01))
    prof = LoadProfile(load, 0.01)
    a = prof.sample(600, np.random.default_rng(42))
    b = prof.sample(600, np.random.default_rng(42))
    c = prof.sample(600, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    steps = np.abs(np.diff(a, axis=0))
    assert steps[:, 0].max() <= 0.01 + 1e-12 and steps[:, 1].max() <= 0.005 + 1e-12
    assert steps[:, 0].max() == pytest.approx(0.01)  # the bound is active with this sigma


def test_csv_profile(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("t_s,dp_mw,dq_mvar\n0,0,0\n1,0.5,0.1\n")
    prof = LoadProfile(LoadConfig(profile="csv", csv_path=str(f)), 0.01)
    path = prof.sample(200, np.random.default_rng(0))
    assert path[50].tolist() == pytest.approx([0.25, 0.05])
    assert path[200].tolist() == pytest.approx([0.5, 0.1])


@pytest.mark.parametrize(
    "text, fragment",
    [("t_s,dp_mw\n0,0\n", "columns"), ("t_s,dp_mw,dq_mvar\n1,0,0\n0,0,0\n", "increasing"),
     ("t_s,dp_mw,dq_mvar\n0,abc,0\n", "numeric"), ("t_s,dp_mw,dq_mvar\n0,nan,0\n", "non-finite")],
)
def test_csv_profile_validation(tmp_path, text, fragment):
    f = tmp_path / "p.csv"
    f.write_text(text)
    with pytest.raises(ConfigError, match=fragment):
        LoadProfile(LoadConfig(profile="csv", csv_path=str(f)), 0.01)


def test_missing_csv_is_a_config_error():
    with pytest.raises(ConfigError, match="load.csv_path"):
        LoadProfile(LoadConfig(profile="csv", csv_path="/nonexistent.csv"), 0.01)


def test_spread_keeps_totals_and_shares():
    base_p = np.array([0.0, 1.0, 3.0])
    base_q = np.array([0.0, 2.0, 2.0])
    p, q = spread(np.array([[0.4, 0.2]]), base_p, base_q)
    np.testing.assert_allclose(p, [[0.0, 1.1, 3.3]])
    np.testing.assert_allclose(q, [[0.0, 2.1, 2.1]])
