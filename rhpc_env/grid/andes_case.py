"""ANDES cases of the primary dynamics (``dynamics.py``): the cross-check of tests/test_andes.py.

ANDES (Cui, Li and Tomsovic 2021, https://github.com/CURENT/andes) is an optional dependency
(``pip install rhpc-env[andes]``); it is imported only inside :func:`build_system`.

With n_q = 0 (constant |E|) our grid-forming DG is, equation for equation, ANDES's classical
machine GENCLS. Ours, on the DG's rating S_n (MVA), with m_p in Hz/MW and f_n the nominal
frequency::

    tau_f dP_m/dt = P_e - P_m,   Delta f = m_p (P_set - P_m),   d delta/dt = 2 pi Delta f.

Write omega = 1 + Delta f / f_n (pu). Then P_m = P_set - (f_n / m_p) (omega - 1), so
dP_m/dt = -(f_n / m_p) d omega/dt and the filter becomes the swing equation

    (tau_f f_n / m_p) d omega/dt = P_set - P_e - (f_n / m_p) (omega - 1)          (MW),

which on S_n is GENCLS's M d omega/dt = tm - te - D (omega - 1), d delta/dt = 2 pi f_n (omega - 1)
with (:func:`gencls_params`)

    m_p,pu = m_p S_n / f_n   (pu of frequency per pu of power),
    M = tau_f / m_p,pu  (s, "2H"),   D = 1 / m_p,pu  (pu),   tm = P_set / S_n,

te = P_e / S_n (GENCLS's air-gap power equals the terminal P_e with ra = 0), xd1 = X_c (pu on
S_n) and GENCLS's constant EMF vf = |E|. On the default DGs (m_p = 0.5 Hz/MW, S_n = 1 MVA,
tau_f = 0.05 s, f_n = 60 Hz): m_p,pu = 1/120, M = 6 s, D = 120. The map is exact, so the two models
differ only by their integrators (ANDES: implicit trapezoid, order 2; ours: RK4 by default).

The case (:func:`build_system`) is taken from our own model, not rebuilt from pandapower, so that
both sides solve the same network: one ANDES ``Line`` per off-diagonal entry of the feeder's Ybus
(``FeederModel.ybus``, pandapower's, on ``sn_mva``), a ``Shunt`` where a row does not sum to
zero, one ``PQ`` per loaded bus, the GFLs as constant-power ``PQ`` injections at their outputs,
and the GFMs as GENCLS behind a ``Slack`` (the reference GFM) or ``PV`` static generator whose
setpoints (|V| at every GFM bus, P_e of the others) are our equilibrium's, so ANDES's power flow
reproduces our initial state and its GENCLS initialise to our E and delta.

Loads: ANDES converts PQ loads to constant impedance before a time-domain run (``PQ.config``
p2p = 0, p2z = 1 by default); ours are constant power, so :func:`build_system` sets p2p = q2q = 1,
p2z = q2z = 0 (and pq2z = 0, no switching to impedance at low voltage). A time-domain load change
must then act on the constant ``PQ.Ppf`` (the power the TDS equations use), not on ``p0`` (used
by the power flow only): the step is an ``Alter`` event setting Ppf to the stepped load.
"""

from __future__ import annotations

import math
import time
import types
from dataclasses import dataclass

import numpy as np

from rhpc_env.grid.dynamics import DynamicModel, DynamicsOutput

SYSTEM_MVA = 100.0  # ANDES's system base (PQ p0/q0, static-generator setpoints, Ppf are on it)


def gencls_params(m_p_hz_per_mw: float, tau_f_s: float, s_n_mva: float,
                  f_n_hz: float) -> tuple[float, float]:
    """GENCLS (M in s, D in pu), both on the machine base ``s_n_mva``, of a GFM with droop
    ``m_p_hz_per_mw`` and power-filter time constant ``tau_f_s`` (module docstring)."""
    m_p_pu = m_p_hz_per_mw * s_n_mva / f_n_hz
    return tau_f_s / m_p_pu, 1.0 / m_p_pu


@dataclass
class AndesResult:
    """One ANDES time-domain run, on ANDES's own time grid.

    Attributes:
        t_s: (n_t,) times.
        freq_gfm_hz: (n_t, n_gfm) each GFM's frequency deviation (omega - 1) f_n.
        p_gfm_mw, q_gfm_mvar: (n_t, n_gfm) each GFM's terminal P_e, Q_e.
        vm_pu: (n_t, n_bus) bus voltage magnitudes.
        wall_s: wall time of ``TDS.run`` alone.
        exit_code: ANDES's ``System.exit_code`` (0: clean).
        busted: ANDES's TDS gave up.
    """

    t_s: np.ndarray
    freq_gfm_hz: np.ndarray
    p_gfm_mw: np.ndarray
    q_gfm_mvar: np.ndarray
    vm_pu: np.ndarray
    wall_s: float
    exit_code: int
    busted: bool


def build_system(
    model: DynamicModel, out0: DynamicsOutput, p_load_mw: np.ndarray, q_load_mvar: np.ndarray,
    p_step_mw: np.ndarray, *, t_step_s: float, tf_s: float, h_s: float, f_n_hz: float = 60.0,
    vn_kv: float = 12.66, tol: float = 1e-10, pq_config: dict | None = None,
    event: str = "alter", event_eps_s: float | None = None,
):
    """An ANDES ``System`` (set up, power flow solved, TDS configured) of ``model`` at its
    equilibrium ``out0`` (row 0 of :func:`dynamics.initialise`'s output; n_q must be 0), the loads
    (n_bus,) and a load step ``p_step_mw`` (n_bus,) applied at ``t_step_s`` by ``Alter`` events on
    the PQ loads' Ppf. Fixed step ``h_s`` (no shrinking) to ``tf_s``, Newton tolerance ``tol`` on
    the largest variable update (ANDES's default 1e-4 gives the same trajectories here to 1e-8
    of the peak: its Newton converges quadratically; the tight value is only a margin).
    ``pq_config`` overrides the PQ conversion weights (default: constant power). ``event``:
    ``"alter"`` sets the loads' Ppf, ``"toggle"`` connects a second PQ load per stepped bus
    (the same step under constant power). ``event_eps_s``: ANDES brackets every event time t_e
    with extra steps at t_e -+ 1e-4 s and its trapezoid takes the step t_e -> t_e + 1e-4 with the
    pre-event derivative, which delays the response by about 5e-5 s; a smaller value here
    (passed to ``System.store_switch_times``) shrinks that delay (tests/test_andes.py)."""
    import andes

    if not model.islanded:
        raise ValueError("build_system: islanded models only (no infinite bus in the case)")
    if event not in ("alter", "toggle"):
        raise ValueError(f"build_system: event must be 'alter' or 'toggle', got {event!r}")
    if np.any(model.n_q != 0.0):
        raise ValueError("build_system: GENCLS has a constant EMF; the model needs n_q = 0")
    feeder, prm = model.feeder, model.params
    pq_cfg = {"pq2z": 0, "p2p": 1.0, "p2i": 0.0, "p2z": 0.0, "q2q": 1.0, "q2i": 0.0, "q2z": 0.0}
    pq_cfg.update(pq_config or {})
    tds_cfg = {"tf": tf_s, "tstep": h_s, "fixt": 1, "shrinkt": 0, "tol": tol, "no_tqdm": 1,
               "criteria": 0}
    ss = andes.System(default_config=True, no_output=True)
    for section, values in ((ss.PQ.config, pq_cfg), (ss.TDS.config, tds_cfg)):
        for key, value in values.items():
            setattr(section, key, value)
    sn, n_bus = feeder.sn_mva, feeder.n_bus
    for b in range(n_bus):
        ss.add("Bus", {"idx": b, "name": f"bus{b}", "Vn": vn_kv})
    ybus = feeder.ybus
    for i in range(n_bus):
        for j in range(i + 1, n_bus):
            if ybus[i, j] != 0:
                z = -1.0 / ybus[i, j]
                ss.add("Line", {"bus1": i, "bus2": j, "Sn": sn, "Vn1": vn_kv, "Vn2": vn_kv,
                                "r": z.real, "x": z.imag})
        y_sh = ybus[i].sum()
        if abs(y_sh) > 1e-12:
            ss.add("Shunt", {"bus": i, "Sn": sn, "Vn": vn_kv, "g": y_sh.real, "b": y_sh.imag})
    loaded = np.flatnonzero((p_load_mw != 0) | (q_load_mvar != 0) | (p_step_mw != 0))
    for b in loaded:
        ss.add("PQ", {"idx": f"load{b}", "bus": int(b), "Vn": vn_kv,
                      "p0": p_load_mw[b] / SYSTEM_MVA, "q0": q_load_mvar[b] / SYSTEM_MVA})
        if p_step_mw[b] == 0:
            continue
        if event == "alter":
            ss.add("Alter", {"t": t_step_s, "model": "PQ", "dev": f"load{b}", "src": "Ppf",
                             "method": "=", "amount": (p_load_mw[b] + p_step_mw[b]) / SYSTEM_MVA})
        else:  # a second, initially disconnected load, connected at t_step_s
            ss.add("PQ", {"idx": f"step{b}", "bus": int(b), "Vn": vn_kv, "u": 0,
                          "p0": p_step_mw[b] / SYSTEM_MVA, "q0": 0.0})
            ss.add("Toggle", {"t": t_step_s, "model": "PQ", "dev": f"step{b}"})
    for g, dg in enumerate(model.gfl_dg):
        ss.add("PQ", {"idx": f"gfl{g}", "bus": int(feeder.dg_bus[dg]), "Vn": vn_kv,
                      "p0": -out0.p_dg_mw[0, dg] / SYSTEM_MVA,
                      "q0": -out0.q_dg_mvar[0, dg] / SYSTEM_MVA})
    for g, dg in enumerate(model.gfm_dg):
        bus = int(feeder.dg_bus[dg])
        s_n = prm.x_c_pu * sn / float(model.x_c[g])  # the DG's rating (MVA)
        static = {"idx": f"sg{g}", "bus": bus, "Sn": s_n, "Vn": vn_kv,
                  "v0": float(out0.vm_pu[0, bus]), "p0": float(out0.p_dg_mw[0, dg]) / SYSTEM_MVA}
        if g == model.reference:
            ss.add("Slack", {**static, "a0": math.radians(float(out0.va_degree[0, bus]))})
        else:
            ss.add("PV", static)
        m, d = gencls_params(float(model.m_p[g]), prm.tau_f_s, s_n, f_n_hz)
        ss.add("GENCLS", {"idx": f"gfm{g}", "bus": bus, "gen": f"sg{g}", "Sn": s_n, "Vn": vn_kv,
                          "fn": f_n_hz, "M": m, "D": d, "xd1": prm.x_c_pu, "ra": 0.0})
    if event_eps_s is not None:
        store = type(ss).store_switch_times
        ss.store_switch_times = types.MethodType(
            lambda self, models, eps=event_eps_s: store(self, models, eps=eps), ss)
    ss.setup()
    ss.PFlow.config.tol = 1e-12
    ss.PFlow.run()
    if not ss.PFlow.converged:
        raise RuntimeError("ANDES power flow did not converge")
    return ss


def run_tds(ss, f_n_hz: float = 60.0) -> AndesResult:
    """Run ``ss``'s time-domain simulation and collect each GFM's trajectories."""
    start = time.perf_counter()
    ss.TDS.run()
    wall = time.perf_counter() - start
    ts = ss.dae.ts
    gen = ss.GENCLS
    omega = ts.x[:, gen.omega.a]
    sb = ss.config.mva
    return AndesResult(
        t_s=np.asarray(ts.t), freq_gfm_hz=(omega - 1.0) * f_n_hz,
        p_gfm_mw=ts.y[:, gen.Pe.a] * sb, q_gfm_mvar=ts.y[:, gen.Qe.a] * sb,
        vm_pu=ts.y[:, ss.Bus.v.a], wall_s=wall, exit_code=int(ss.exit_code),
        busted=bool(ss.TDS.busted))
