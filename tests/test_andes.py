"""ANDES cross-check of the primary dynamics (rhpc_env.grid.dynamics; DESIGN.md 2b, issue 10).

Run with ``python -m pytest -m slow tests/test_andes.py`` in a venv that has ANDES
(``pip install rhpc-env[andes]``; measured with andes 2.0.0); skipped without it. The cases and
runs are rhpc_env/lab/andes_case.py's (shared with ``python -m rhpc_env.lab.bench env``); the one
test here that is not slow (test_bench_without_andes) checks the bench without ANDES.

The mapping. With n_q = 0 (constant |E|) a GFM of ours is ANDES's classical machine GENCLS.
Ours, on the DG's rating S_n, with m_p in Hz/MW and f_n the nominal frequency (60 Hz)::

    tau_f dP_m/dt = P_e - P_m,   Delta f = m_p (P_set - P_m),   d delta/dt = 2 pi Delta f.

With omega = 1 + Delta f / f_n (pu), P_m = P_set - (f_n / m_p) (omega - 1), so
dP_m/dt = -(f_n / m_p) d omega/dt, and the filter is the swing equation

    (tau_f f_n / m_p) d omega/dt = P_set - P_e - (f_n / m_p) (omega - 1)        (MW).

Divided by S_n it is GENCLS's M d omega/dt = tm - te - D (omega - 1), d delta/dt =
2 pi f_n (omega - 1), with m_p,pu = m_p S_n / f_n (pu frequency per pu power) and

    M = tau_f / m_p,pu = tau_f f_n / (m_p S_n)  (s, "2H" on S_n),   D = 1 / m_p,pu  (pu on S_n),
    tm = P_set / S_n,   te = P_e / S_n (ra = 0),   xd1 = X_c (pu on S_n),   vf = |E| constant.

Default DG (m_p = 0.5 Hz/MW, S_n = 1 MVA, tau_f = 0.05 s): M = 6 s, D = 120. ANDES converts M, D
and xd1 from S_n to its 100 MVA system base itself; PQ loads and static-generator setpoints are
given on the system base. n_q cannot be 0 through the config (droop_q_pu_per_mvar must be > 0),
so the model is built as usual and its ``n_q`` array replaced by zeros (``dataclasses.replace``
on the frozen DynamicModel): exact, no tiny-droop approximation.

The cases (islanded, every load constant power, a 0.2 MW step at t = 0.1 s, 2 s, h = 1 ms on both
sides; ours classical RK4 (the default scheme), ANDES implicit trapezoid; the initial P_set of
each GFM is its equilibrium P_m, so both start at omega = 1):

* two GFMs on a 3-bus 12.66 kV line (0 - load - 2), unequal machines (1 MVA at 0.5 Hz/MW and
  0.5 MVA at 1.0 Hz/MW: M = 6 s and D = 120 on each one's own base, i.e. M S_n = 6 / 3 MW s and
  D S_n = 120 / 60 MW per pu frequency), the step at the load bus;
* the islanded case33bw scenario: DG1 and DG3 as GENCLS, the three GFLs as constant PQ
  injections at their outputs (a held GFL command keeps our GFL's lag at rest), the step spread
  over the load buses by base share as in tests/test_dynamics.py.

Reached (max abs difference after the step / the trajectory's peak deviation, worst GFM), with
ANDES as shipped: P_e 5e-6 (small) / 1.0e-4 (feeder), frequency 1.0e-3 / 1.1e-3, COI frequency
1.0e-3 / 1.0e-3. The frequency residual is ANDES's event handling: it adds steps at t_e -+ 1e-4 s
around every event, and its trapezoid takes the step t_e -> t_e + 1e-4 s with the derivative
f(t_e) evaluated before the event, so its response starts about 5e-5 s late: an error
0.5 * 1e-4 s * dP_e / tau_f in P_m, i.e. 5e-5 Hz on the 0.05 Hz deviation. With the bracket shrunk
to 1e-6 s (``event_eps_s``) the frequency residual falls to 3.4e-5 / 4.7e-5 of the peak and P_e to
5e-6 / 2.4e-5, the level of two order-2 integrators at 1 ms (ours moves by 1.5e-5 of the peak from
h = 1 ms to 0.25 ms). The asserted bounds are 2.5e-3 (frequency) and 5e-4 (P_e) of the peak,
inside the 1 % asked.

The 8 % split reported earlier (0.0992 / 0.0974 MW in ANDES against 0.1080 / 0.0923 MW here the
instant after the step) was not ANDES: with the same step both give 0.10781 / 0.09247 MW 1 ms
after it, to 1e-7 MW (test_instant_after_the_step_splits_alike). Three things differ between the
two numbers, each reproduced here: (1) ANDES's default PQ conversion (p2p = 0, p2z = 1) makes every
load constant impedance in the TDS, so the GFMs take 0.1991 MW instead of 0.2003 (spread step);
(2) a step at one bus splits differently from one spread by base share (all 0.2 MW at pandapower
bus 17, as constant impedance: 0.1154 / 0.0811, total 0.1966); (3) 0.0992 / 0.0974 is what that
bus-17 constant-impedance step gives 0.245 s later, mid-swing, not the instant after (to 3e-5 MW,
total 0.1966). The earlier script is not kept, so (2)-(3) are a reconstruction: the best of 66
variants (the step at each load bus or spread, constant power or impedance); next best is bus 16
at constant power, 0.0992 / 0.0974, total 0.1967, also 0.245 s after the step. Traps on the way:
``andes.System(config={...})`` applies only the ``System`` section, so ``PQ`` and ``TDS`` settings
passed that way are silently dropped (tstep stays 1/30 s, loads stay impedance), and altering
``PQ.p0`` in a TDS does nothing (the TDS uses the constant ``Ppf``; under p2z = 1 not even that).
The builder sets the configs on the models (rhpc_env/lab/andes_case.py).
"""

import dataclasses
import importlib.util
import sys

import numpy as np
import pandapower as pp
import pytest
from scipy.interpolate import CubicSpline

from rhpc_env.config import DGConfig, load_config
from rhpc_env.grid import powerflow
from rhpc_env.lab import andes_case as ac
from rhpc_env.lab import bench
from rhpc_env.lab.andes_case import H_S, STEP_MW, T_END_S, T_STEP_S, Case

REL_F, REL_P = 2.5e-3, 5e-4  # asserted bounds, fractions of the peak deviation (docstring)
HAVE_ANDES = importlib.util.find_spec("andes") is not None


def andes_test(fn):
    """Slow (``-m slow``), and skipped without ANDES."""
    needs = pytest.mark.skipif(not HAVE_ANDES, reason="needs andes (pip install rhpc-env[andes])")
    return pytest.mark.slow(needs(pytest.mark.usefixtures("_quiet_andes")(fn)))


def test_bench_without_andes(monkeypatch):
    """Not slow, no ANDES needed: with andes not importable the bench's ANDES figures are None
    (``speedup_vs_andes``: null) and nothing else breaks; our side of the case still builds."""
    monkeypatch.setitem(sys.modules, "andes", None)  # ``import andes`` raises ImportError
    assert bench.andes_speedups() == (None, None)
    with pytest.raises(ImportError):
        ac.timing(ac.feeder_case(), repeats=1)


@pytest.fixture(scope="module")
def _quiet_andes():
    import andes

    andes.config_logger(stream_level=40)  # errors only (ANDES logs every Alter at INFO)


def _two_gfm_net(cfg):
    """3 buses at 12.66 kV (10 MVA base like case33bw): GFM A - line - load - line - GFM B."""
    net = pp.create_empty_network(sn_mva=10.0)
    bus = [pp.create_bus(net, vn_kv=12.66) for _ in range(3)]
    for a, b, r, x in ((0, 1, 0.6, 0.5), (1, 2, 1.2, 0.9)):
        pp.create_line_from_parameters(net, bus[a], bus[b], length_km=1.0, r_ohm_per_km=r,
                                       x_ohm_per_km=x, c_nf_per_km=0.0, max_i_ka=1.0)
    pp.create_load(net, bus[1], p_mw=1.0, q_mvar=0.5)
    for dg in cfg.dgs:
        pp.create_sgen(net, dg.bus, p_mw=dg.p_mw, q_mvar=dg.q_mvar, name=dg.name)
    pp.create_ext_grid(net, bus[0], vm_pu=1.0)
    return net


@pytest.fixture(scope="module")
def small():
    """Two unequal GFMs on the 3-bus line, the step at the load bus."""
    base = load_config("islanded")
    dgs = (DGConfig(name="A", kind="gfm", bus=0, p_mw=0.8, q_mvar=0.6, droop_p_hz_per_mw=0.5),
           DGConfig(name="B", kind="gfm", bus=2, p_mw=0.4, q_mvar=0.3, droop_p_hz_per_mw=1.0))
    cfg = dataclasses.replace(base, dgs=dgs, reference_gfm="A", dt_s=H_S)
    with pytest.MonkeyPatch.context() as mp:  # build_feeder's network: ours instead of case33bw
        mp.setattr(powerflow, "make_net", _two_gfm_net)
        feeder = powerflow.build_feeder(cfg)
    step = np.zeros(feeder.n_bus)
    step[1] = STEP_MW
    return ac.prepare_case(cfg, feeder, step)


@pytest.fixture(scope="module")
def feeder33():
    """The islanded case33bw scenario (GFLs held), the step spread by base share."""
    return ac.feeder_case()


def _andes(case: Case, t_end=T_END_S, **kwargs) -> ac.AndesResult:
    res = ac.run_andes(case, t_end, **kwargs)
    assert res.exit_code == 0 and not res.busted
    return res


def _coi(case: Case, f):
    """Centre of inertia of per-GFM deviations f (n, n_gfm): weights M_i S_n,i ~ 1 / m_p,i."""
    w = 1.0 / case.model.m_p
    return f @ w / w.sum()


def _relative_errors(case: Case, ours, res: ac.AndesResult):
    """Max |ANDES - ours| after the step over each trajectory's peak deviation: P_e, f per GFM,
    f COI. ANDES's post-event samples (t_e + 1e-4 + k h) are put on our grid by a cubic spline."""
    t, p, _, f, coi, _ = ours
    post = t > T_STEP_S + 1e-9
    m = res.t_s > T_STEP_S + 1e-9
    p_a = CubicSpline(res.t_s[m], res.p_gfm_mw[m])(t[post])
    f_a = CubicSpline(res.t_s[m], res.freq_gfm_hz[m])(t[post])
    peak_p = np.abs(p - case.out0.p_dg_mw[0, case.model.gfm_dg]).max(0)
    return (np.abs(p_a - p[post]).max(0) / peak_p,
            np.abs(f_a - f[post]).max(0) / np.abs(f).max(0),
            np.abs(_coi(case, f_a) - coi[post]).max() / np.abs(coi).max())


@pytest.fixture(scope="module", params=["small", "feeder33"])
def run_pair(request):
    case = request.getfixturevalue(request.param)
    return request.param, case, ac.run_ours(case), _andes(case)


# --------------------------------------------------------------------------------------------


@andes_test
def test_gencls_parameters():
    """The mapping on the default DG: M = 6 s, D = 120 on 1 MVA."""
    m, d = ac.gencls_params(0.5, 0.05, 1.0, 60.0)
    assert (m, d) == pytest.approx((6.0, 120.0), rel=1e-12)
    # 0.5 MVA at 1.0 Hz/MW: the same per unit of its own rating, half the MW-s and MW per pu
    assert ac.gencls_params(1.0, 0.05, 0.5, 60.0) == pytest.approx((6.0, 120.0), rel=1e-12)


@andes_test
def test_power_flow_is_our_equilibrium(feeder33, small):
    """ANDES's power flow and GENCLS initialisation reproduce our initial state: |V| at every
    bus, each GFM's P_e, Q_e and |E|, and ANDES's M, D on its system base."""
    for case in (small, feeder33):
        model, out0 = case.model, case.out0
        ss = ac.build_system(model, out0, case.p_load[0], case.q_load[0], case.step,
                             t_step_s=T_STEP_S, tf_s=0.2, h_s=H_S)
        assert ss.PQ.config.p2p == 1.0 and ss.PQ.config.p2z == 0.0 and ss.TDS.config.tstep == H_S
        assert np.abs(ss.Bus.v.v - out0.vm_pu[0]).max() < 1e-8
        ss.TDS.init()
        gen, sb = ss.GENCLS, ss.config.mva
        assert np.abs(gen.Pe.v * sb - out0.p_dg_mw[0, model.gfm_dg]).max() < 1e-8
        assert np.abs(gen.Qe.v * sb - out0.q_dg_mvar[0, model.gfm_dg]).max() < 1e-8
        assert np.abs(gen.vf.v - np.abs(out0.e[0])).max() < 1e-8
        s_n = model.params.x_c_pu * model.sn_mva / model.x_c
        m, d = ac.gencls_params(model.m_p, model.params.tau_f_s, s_n, 60.0)
        assert gen.M.v == pytest.approx(m * s_n / sb, rel=1e-12)
        assert gen.D.v == pytest.approx(d * s_n / sb, rel=1e-12)


@andes_test
def test_instant_after_the_step_splits_alike(feeder33):
    """1 ms after the load step both models split it the same way: 0.1078 / 0.0925 MW on the
    feeder, 0.2003 in all (ANDES with its event bracket shrunk to 1e-6 s, so that its samples
    fall 1e-6 s off ours)."""
    case = feeder33
    t, p, *_ = ac.run_ours(case, t_end_s=T_STEP_S + 0.01)
    res = _andes(case, t_end=T_STEP_S + 0.01, event_eps_s=1e-6)
    p0 = case.out0.p_dg_mw[0, case.model.gfm_dg]
    k = int(np.argmin(np.abs(t - (T_STEP_S + H_S))))
    i = int(np.argmin(np.abs(res.t_s - (T_STEP_S + H_S))))
    assert abs(res.t_s[i] - t[k]) < 2e-6
    np.testing.assert_allclose(res.p_gfm_mw[i] - p0, p[k] - p0, atol=2e-6)
    np.testing.assert_allclose(p[k] - p0, [0.1078, 0.0925], atol=1e-4)
    assert (p[k] - p0).sum() == pytest.approx(0.2003, abs=1e-4)


@andes_test
def test_load_step_trajectories_agree(run_pair):
    """Frequency (each GFM and COI) and each GFM's P_e after the 0.2 MW step: ANDES as shipped
    against ours, within REL_F / REL_P of the peak deviation; both settle at the droop frequency."""
    name, case, ours, res = run_pair
    t, p, q, f, coi, _ = ours
    pre = res.t_s < T_STEP_S - 1e-9
    assert np.abs(res.freq_gfm_hz[pre]).max() < 1e-9  # ANDES starts at our equilibrium
    assert np.abs(res.p_gfm_mw[pre] - case.out0.p_dg_mw[0, case.model.gfm_dg]).max() < 1e-8
    err_p, err_f, err_coi = _relative_errors(case, ours, res)
    print(f"\n{name}: P_e {err_p}, f {err_f}, f COI {err_coi:.3g} (of the peak)")
    assert err_p.max() <= REL_P, f"{name}: P_e error {err_p} of the peak"
    assert err_f.max() <= REL_F and err_coi <= REL_F, f"{name}: f error {err_f}, COI {err_coi}"
    droop = -STEP_MW / (1.0 / case.model.m_p).sum()  # plus the losses' change
    assert coi[-1] == pytest.approx(droop, rel=0.03)
    assert res.freq_gfm_hz[-1] == pytest.approx(f[-1], abs=1e-6)


@andes_test
@pytest.mark.parametrize("name", ["small", "feeder33"])
def test_event_bracket_is_the_frequency_residual(request, name):
    """ANDES's 1e-4 s event bracket is what is left of the frequency difference: shrunk to
    1e-6 s it falls 20-fold, to 1e-4 of the peak (P_e to 5e-5), two order-2 integrators' level."""
    case = request.getfixturevalue(name)
    ours = ac.run_ours(case)
    err_p, err_f, err_coi = _relative_errors(case, ours, _andes(case, event_eps_s=1e-6))
    print(f"\n{name}, 1e-6 s bracket: P_e {err_p}, f {err_f}, f COI {err_coi:.3g}")
    assert err_p.max() <= 5e-5 and err_f.max() <= 1e-4 and err_coi <= 1e-4


@andes_test
def test_andes_defaults_are_constant_impedance(feeder33):
    """Why the builder sets PQ.config: under ANDES's defaults (p2p = 0, p2z = 1) the same step,
    connected as a second load, is an impedance and the GFMs take 0.1991 MW, not 0.2003; and
    altering p0 (not Ppf) changes nothing in a time-domain run."""
    case = feeder33
    p0 = case.out0.p_dg_mw[0, case.model.gfm_dg]
    z = {"p2p": 0.0, "p2z": 1.0, "q2q": 0.0, "q2z": 1.0}
    res = _andes(case, t_end=T_STEP_S + 0.005, pq_config=z, event="toggle")
    total = (res.p_gfm_mw[-1] - p0).sum()
    assert total == pytest.approx(0.1991, abs=2e-4)
    res = _andes(case, t_end=T_STEP_S + 0.005, event="toggle")  # constant power: as Alter
    assert (res.p_gfm_mw[-1] - p0).sum() == pytest.approx(0.2003, abs=1e-4)
    ss = ac.build_system(case.model, case.out0, case.p_load[0], case.q_load[0], 0 * case.step,
                         t_step_s=T_STEP_S, tf_s=T_STEP_S + 0.005, h_s=H_S)
    ss.TDS.init()  # then raise every load's p0 by the step: the TDS equations use Ppf only
    for k, idx in enumerate(ss.PQ.idx.v):
        ss.PQ.set("p0", idx, ss.PQ.p0.v[k] + case.step[int(ss.PQ.bus.v[k])] / ac.SYSTEM_MVA,
                  attr="v")
    ss.TDS.run()
    assert np.abs(ss.GENCLS.Pe.v * ss.config.mva - p0).max() < 1e-9


@andes_test
def test_timing_against_andes(feeder33):
    """Wall time of the same 2 s run (0.2 MW step, h = 1 ms) on the feeder: ANDES's TDS.run alone
    against ours, at dt = h = 1 ms (2000 calls) and at the default dt = 10 ms (200 calls, one
    RK4 step each), best of 3 each (``ac.timing``, as the benchmark's speedup_vs_andes)."""
    t = ac.timing(feeder33, repeats=3)
    print(f"\nANDES TDS.run {t.andes_s:.3f} s (build + power flow {t.andes_build_s:.3f} s, "
          f"{t.andes_points} points); ours {t.ours_s * 1e3:.1f} ms (dt = 1 ms), "
          f"{t.ours_default_s * 1e3:.1f} ms (dt = 10 ms, default scheme): speedup "
          f"{t.andes_s / t.ours_s:.0f}x / {t.andes_s / t.ours_default_s:.0f}x")
    assert t.ours_default_s < t.andes_s
