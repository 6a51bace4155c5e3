"""Time-scale separation of the primary and secondary layers (DESIGN.md 2b), measured, and how
the case-study results move as it changes (``train/timescales.py``).

For each variant (:data:`VARIANTS`: secondary step size c, GFM filter tau_f, GFL lag tau_gfl;
X_c and the droops as configured), on the islanded feeder:

* primary settling (:func:`primary_settling`): the 2 % settling time after a +0.2 MW /
  +0.1 MVAr load step with every setpoint held (the dynamic model alone, no secondary control)
  of the GFMs' P_e, Q_e, filtered P_m and frequency, and of the GFL lag (ln 50 tau_gfl); the
  largest;
* secondary settling (:func:`secondary_settling`): the 2 % settling time of the increments x
  after the same step under RHPC on the quasi-static model (an instantaneous primary layer), on
  an ideal channel;
* the paper's case studies under the dynamic model (:func:`case_figures`,
  :mod:`rhpc_env.lab.studies`, seeds 0..N-1): the active-DG P bands, the recovery-overshoot
  ratio, the GFM Q sync error, the peak GFM frequency deviation and RoCoF.

"x% settling time" (:func:`settling_time`): the last sample time after the step at which some
unit is more than x % of the largest change away from its final value (the mean of the last
0.5 s), minus the step time. :func:`run` writes ``timescales.json`` and ``timescales.md``
(atomically).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from rhpc_env import sim
from rhpc_env.atomic import atomic_write_bytes
from rhpc_env.config import ScenarioConfig, load_config
from rhpc_env.grid import dynamics
from rhpc_env.lab import studies

STEP_S = 0.5  # the load step's time
STEP_MW, STEP_MVAR = 0.2, 0.1
HORIZON_S = 3.0
SETTLE_FRACTION = 0.02
# (c, tau_f_s, tau_gfl_s): the default first; then the separation shrinks, by a faster secondary
# (larger c) or a slower primary (larger tau_f, tau_gfl); last the defaults before the choice
VARIANTS = [(0.05, 0.05, 0.05), (0.07, 0.05, 0.05), (0.1, 0.05, 0.05), (0.3, 0.05, 0.05),
            (0.05, 0.05, 0.1), (0.05, 0.1, 0.2), (0.3, 0.05, 0.1)]


def variant_config(cfg: ScenarioConfig, c: float, tau_f: float, tau_gfl: float
                   ) -> ScenarioConfig:
    """``cfg`` with the variant's c, tau_f, tau_gfl and the fewest sub-steps the scheme allows."""
    dyn = dataclasses.replace(cfg.dynamics, tau_f_s=tau_f, tau_gfl_s=tau_gfl)
    bound = dyn.H_BOUND[dyn.scheme] * min(tau_f, tau_gfl)
    dyn = dataclasses.replace(dyn, substeps=max(1, math.ceil(cfg.dt_s / bound - 1e-9)))
    return cfg.replace(dynamics=dyn, control=dataclasses.replace(cfg.control, c=c))


def settling_time(t: np.ndarray, y: np.ndarray, t0: float) -> float:
    """The ``SETTLE_FRACTION`` settling time (s) after ``t0`` of y (T, units) (module doc)."""
    final = y[t >= t[-1] - 0.5].mean(axis=0)
    start = y[np.argmax(t >= t0 - 1e-9) - 1]
    band = SETTLE_FRACTION * np.abs(final - start).max()
    outside = np.flatnonzero((np.abs(y - final) > band).any(axis=1) & (t >= t0 - 1e-9))
    return float(t[outside[-1]] - t0 + (t[1] - t[0])) if outside.size else 0.0


def step_loads(params: sim.SimParams) -> tuple[np.ndarray, ...]:
    """(1, n_bus) base loads and the stepped ones (the step shared as the load fluctuation)."""
    f = params.feeder
    p0, q0 = f.base_p_load_mw[None], f.base_q_load_mvar[None]
    return p0, q0, p0 + STEP_MW * params.load_share_p, q0 + STEP_MVAR * params.load_share_q


def primary_settling(cfg: ScenarioConfig) -> float:
    """The GFMs' P_e settling after the load step with setpoints held, or the GFL lag's."""
    params = sim.make_params(cfg.replace(physics="dynamic"), predictor="hold")
    model = params.dynamics
    p_set, q_set = params.p_base[None], params.q_base[None]
    p0, q0, p1, q1 = step_loads(params)
    state, out = dynamics.initialise(model, p0, q0, p_set, q_set)
    n = int(round(HORIZON_S / cfg.dt_s))
    k_step = int(round(STEP_S / cfg.dt_s))
    rows = [_gfm_signals(model, state, out)]
    for k in range(n):
        loads = (p0, q0) if k < k_step else (p1, q1)
        state, out = dynamics.step(model, state, *loads, p_set, q_set)
        rows.append(_gfm_signals(model, state, out))
    t = np.arange(n + 1) * cfg.dt_s
    signals = np.array(rows)  # (T + 1, 4, G): each signal settles on its own scale
    gfm = max(settling_time(t, signals[:, j], STEP_S + cfg.dt_s) for j in range(4))
    return max(gfm, math.log(1 / SETTLE_FRACTION) * cfg.dynamics.tau_gfl_s)


def _gfm_signals(model: dynamics.DynamicModel, state: dynamics.DynamicsState,
                 out: dynamics.DynamicsOutput) -> np.ndarray:
    """(4, G): the GFMs' P_e, Q_e, filtered P_m and frequency deviation."""
    g = model.gfm_dg
    return np.stack([out.p_dg_mw[0, g], out.q_dg_mvar[0, g], state.p_m_mw[0],
                     out.freq_gfm_hz[0]])


def secondary_settling(cfg: ScenarioConfig) -> float:
    """The increments' settling after the load step under RHPC, quasi-static, ideal channel."""
    load = dataclasses.replace(cfg.load, profile="ramp", ramp=dataclasses.replace(
        cfg.load.ramp, points=((0.0, 0.0, 0.0), (STEP_S, 0.0, 0.0),
                               (STEP_S + cfg.dt_s, STEP_MW, STEP_MVAR))))
    comm = dataclasses.replace(cfg.comm, tau_max_s=0.0, loss_prob=0.0, pcc_loss_prob=0.0)
    fdi = dataclasses.replace(cfg.fdi, attack=None)
    cfg = cfg.replace(physics="quasi_static", load=load, comm=comm, fdi=fdi,
                      episode_steps=int(round(HORIZON_S / cfg.dt_s)))
    run = studies.run_case(cfg, [0], predictor="hold")
    x = run.x[0].reshape(len(run.t), -1)
    return settling_time(run.t, x, STEP_S + cfg.dt_s)


def case_figures(c: float, tau_f: float, tau_gfl: float, seeds: list[int]) -> dict[str, float]:
    """The dynamic case studies' headline metrics under the variant (means over ``seeds``)."""
    out: dict[str, float] = {}
    for mode in ("grid_connected", "islanded"):
        m = {}
        for protocol in ("rhpc", "traditional"):
            cfg = variant_config(studies.case_study_config(mode, protocol, physics="dynamic"),
                                 c, tau_f, tau_gfl)
            m[protocol] = studies.case_metrics(studies.run_case(cfg, seeds))
        tag = "gc" if mode == "grid_connected" else "isl"
        for protocol, short in (("rhpc", "rhpc"), ("traditional", "trad")):
            out[f"band_p_active_{tag}_{short}"] = float(np.nanmean(m[protocol]["band_p_active"]))
        if mode == "grid_connected":
            out["overshoot_ratio_gc"] = float(np.mean(m["traditional"]["overshoot_mw"])
                                              / np.mean(m["rhpc"]["overshoot_mw"]))
        else:
            out["gfm_sync_q_isl_rhpc"] = float(np.mean(m["rhpc"]["gfm_sync_q"]))
            out["freq_peak_isl_rhpc_hz"] = float(np.mean(m["rhpc"]["gfm_freq_dev_max_hz"]))
            out["rocof_isl_rhpc_hz_per_s"] = float(np.mean(m["rhpc"]["rocof_hz_per_s"]))
            out["gfm_p_min_isl_trad_mw"] = float(np.mean(
                m["traditional"]["gfm_p_min_after_drop_mw"]))
    return out


COLUMNS = [
    ("c", "c"), ("tau_f_s", "tau_f (s)"), ("tau_gfl_s", "tau_gfl (s)"),
    ("primary_settling_s", "primary 2 % settling (s)"),
    ("secondary_settling_s", "secondary 2 % settling (s)"), ("ratio", "secondary / primary"),
    ("band_p_active_gc_rhpc", "GC band RHPC"), ("band_p_active_gc_trad", "GC band trad."),
    ("overshoot_ratio_gc", "GC overshoot trad./RHPC"),
    ("band_p_active_isl_rhpc", "isl. band RHPC"), ("band_p_active_isl_trad", "isl. band trad."),
    ("gfm_sync_q_isl_rhpc", "isl. GFM Q sync RHPC"),
    ("freq_peak_isl_rhpc_hz", "isl. peak df RHPC (Hz)"),
    ("rocof_isl_rhpc_hz_per_s", "isl. RoCoF RHPC (Hz/s)"),
    ("gfm_p_min_isl_trad_mw", "isl. min GFM P after drop, trad. (MW)"),
]


def markdown(rows: list[dict], seeds: int) -> str:
    lines = ["| " + " | ".join(label for _, label in COLUMNS) + " |",
             "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[k]:.3g}" for k, _ in COLUMNS) + " |")
    lines += ["", f"Case-study figures: dynamic model, mean over {seeds} seeds; the first row is "
              "the default. Settling: see train/timescales.py."]
    return "\n".join(lines) + "\n"


def run(out: Path, seeds: int) -> list[dict]:
    """Every variant's settling times and case-study figures on seeds 0..``seeds`` - 1, printed
    and written under ``out``; the rows."""
    start = time.perf_counter()
    base = load_config("islanded")
    rows = []
    for c, tau_f, tau_gfl in VARIANTS:
        cfg = variant_config(base, c, tau_f, tau_gfl)
        row = {"c": c, "tau_f_s": tau_f, "tau_gfl_s": tau_gfl,
               "substeps": cfg.dynamics.substeps,
               "primary_settling_s": primary_settling(cfg),
               "secondary_settling_s": secondary_settling(cfg)}
        row["ratio"] = row["secondary_settling_s"] / row["primary_settling_s"]
        row.update(case_figures(c, tau_f, tau_gfl, list(range(seeds))))
        rows.append(row)
        print(", ".join(f"{k} {v:.4g}" for k, v in row.items()), flush=True)
    atomic_write_bytes(out / "timescales.json", json.dumps(rows, indent=2).encode())
    atomic_write_bytes(out / "timescales.md", markdown(rows, seeds).encode())
    print(markdown(rows, seeds))
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return rows
