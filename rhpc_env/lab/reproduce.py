"""The paper's four case studies, their figures and the claims table (``train/reproduce.py``).

Grid-connected and islanded, each with the activation function (RHPC) and without (traditional),
under the paper's mixed faults (:func:`rhpc_env.lab.studies.case_study_config`), on fixed seeds,
under each physics model. Owns the claims (:data:`CLAIMS`: the paper's figure beside ours and
the metric's definition), their table (:func:`claims_table`, :func:`claims_markdown`), the
figures (:func:`plot_case`, :func:`plot_load`, :func:`plot_dynamics`) and the whole run
(:func:`run`), which writes under its folder:

* ``<mode>_<protocol>.png``: P and Q outputs, standardized P and Q increments (seed 0, the first
  physics model; ``<mode>_<protocol>_<physics>.png`` for the others), like the paper's Figs.
  5-6 and 8-9; ``<mode>_load.png``: the total load fluctuation (Figs. 4, 7);
  ``<mode>_dynamics.png``: the GFMs' power and frequency under both protocols (dynamic model);
* ``claims.json`` (rows with keys claim, mode, physics, paper, ours_rhpc, ours_traditional,
  definition) and ``claims.md``: every figure the case studies report beside ours (mean over
  seeds), the physics models side by side, each metric defined in one line;
* ``stability.json`` / ``stability.md``: the paper's Lemma 2 and Theorem 1 checked on the same
  case studies (:mod:`rhpc_env.lab.stability`), and ``stability_islanded_rhpc.png``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rhpc_env.atomic import atomic_save, atomic_write_bytes  # noqa: E402
from rhpc_env.lab import stability, studies  # noqa: E402

MODES = ("grid_connected", "islanded")
PROTOCOLS = ("rhpc", "traditional")
PHYSICS = ("dynamic", "quasi_static")  # the default model first

# (claim, mode, metric, the paper's figure for RHPC and for traditional (None: not reported),
# the metric's definition). Every metric is per seed, then averaged over the seeds.
CLAIMS = [
    ("active-DG P error band", "grid_connected", "band_p_active", 0.09, 0.41,
     "episode max of max - min of x_P over the DGs not saturated at that step"),
    ("active-DG Q error band", "grid_connected", "band_q_active", 0.37, None,
     "the same for x_Q"),
    ("active-DG P error band", "islanded", "band_p_active", 0.15, 0.68, "as above"),
    ("active-DG Q error band", "islanded", "band_q_active", None, 0.73, "as above"),
    ("all-DG P error band", "grid_connected", "band_p_all", None, None,
     "episode max of max - min of x_P over all DGs, saturated ones included"),
    ("all-DG P error band", "islanded", "band_p_all", None, None, "as above"),
    ("all-DG P error band in the last 0.5 s (recovered?)", "grid_connected", "band_p_all_end",
     None, None, "the all-DG P band over the episode's last 0.5 s (9.5-10 s)"),
    ("all-DG P error band in the last 0.5 s (recovered?)", "islanded", "band_p_all_end",
     None, None, "as above"),
    ("GFM-only Q sync error (paper: < 0.036)", "islanded", "gfm_sync_q", 0.036, None,
     "episode max of max - min of x_Q between the GFMs"),
    ("GFM-only P sync error", "islanded", "gfm_sync_p", None, None, "the same for x_P"),
    ("recovery overshoot after t = 4 s, GFM units + PCC (MW)", "grid_connected",
     "overshoot_mw", None, None,
     "after 4 s, how far the GFMs' + PCC's total P passes its final value (mean of the last "
     "0.5 s) in its direction of travel"),
    ("min GFM active power after the load drop (MW)", "grid_connected",
     "gfm_p_min_after_drop_mw", None, None,
     "min over the GFMs and the steps from the load's fall (4 s) on of P"),
    ("max GFM active power after the load drop (MW)", "grid_connected",
     "gfm_p_max_after_drop_mw", None, None, "the same max"),
    ("min GFM active power after the load drop (MW; the paper's surge)", "islanded",
     "gfm_p_min_after_drop_mw", None, None,
     "min over the GFMs and the steps from the load's fall (3.5 s) on of P"),
    ("max GFM active power after the load drop (MW)", "islanded", "gfm_p_max_after_drop_mw",
     None, None, "the same max"),
    ("peak GFM frequency deviation (Hz)", "grid_connected", "gfm_freq_dev_max_hz", None, None,
     "episode max over the GFMs of |f_i - f_0| (quasi-static: 0, the PCC fixes f)"),
    ("peak GFM frequency deviation (Hz)", "islanded", "gfm_freq_dev_max_hz", None, None,
     "as above (quasi-static: the common droop frequency)"),
    ("max RoCoF, GFMs (Hz/s)", "grid_connected", "rocof_hz_per_s", None, None,
     "episode max over the GFMs of |f_i(k) - f_i(k-1)| / dt, dt = 10 ms"),
    ("max RoCoF, GFMs (Hz/s)", "islanded", "rocof_hz_per_s", None, None, "as above"),
    ("max |GFL setpoint increment| (wind-up)", "grid_connected", "gfl_state_max", None, None,
     "episode max over the GFLs of |s_P|, the commanded increment (box: 0.25 for DG2/DG4)"),
    ("max |GFL setpoint increment| (wind-up)", "islanded", "gfl_state_max", None, None,
     "as above"),
    ("steps with a GFL state outside X_i", "grid_connected", "gfl_state_violations", 0, None,
     "steps at which some GFL's s leaves its box X_i (by more than 1e-9)"),
    ("steps with a GFL state outside X_i", "islanded", "gfl_state_violations", 0, None,
     "as above"),
    ("steps with a GFL output outside its limits", "grid_connected", "gfl_output_violations",
     0, 0, "steps at which some GFL's measured P or Q leaves its limits"),
    ("steps with a GFL output outside its limits", "islanded", "gfl_output_violations", 0, 0,
     "as above"),
    ("reference tracking error", "islanded", "tracking_error", None, None,
     "mean over steps, active DGs and P, Q of |x - ref|"),
    ("FDI detection rate", "islanded", "detection_rate", None, None,
     "fraction of compromised links alarmed at least once after the attack starts"),
    ("false-alarm rate (per honest link-step)", "islanded", "false_alarm_rate", None, None,
     "alarms on honest links per honest link-step"),
    ("time to detect (s)", "islanded", "time_to_detect_s", None, None,
     "mean over the detected compromised links of the first alarm's delay after 2 s"),
]
OVERSHOOT_RATIO_PAPER = 3.8
FALSE_ALARM_DEFINITION = "alarms per link-step on attack-free runs, at the default thresholds"


def save_figure(fig: plt.Figure, path: Path) -> None:
    atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    plt.close(fig)


def plot_case(run: studies.CaseRun, title: str, path: Path) -> None:
    """The paper's four panels for seed 0: P, Q outputs and standardized P, Q increments."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    names = [dg.name for dg in run.cfg.dgs]
    kinds = [dg.kind.upper() for dg in run.cfg.dgs]
    panels = [
        (axes[0, 0], run.p_mw[0], "active power (MW)"),
        (axes[0, 1], run.x[0, :, :, 0], "standardized active increment x_P"),
        (axes[1, 0], run.q_mvar[0], "reactive power (MVAr)"),
        (axes[1, 1], run.x[0, :, :, 1], "standardized reactive increment x_Q"),
    ]
    styles = ["-", "--", "-", "--", "-."]  # DG1/DG3 and DG2/DG4 overlap by symmetry
    for ax, data, label in panels:
        for i, name in enumerate(names):
            ax.plot(run.t, data[:, i], styles[i % len(styles)], label=f"{name} ({kinds[i]})",
                    lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.axvline(run.cfg.fdi.start_s, color="k", ls=":", lw=0.8)
    if not run.cfg.islanded:
        axes[0, 0].plot(run.t, run.p_pcc_mw[0], "k--", lw=1, label="PCC")
        axes[1, 0].plot(run.t, run.q_pcc_mvar[0], "k--", lw=1, label="PCC")
    axes[0, 0].legend(fontsize=7, ncol=3)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(title)
    save_figure(fig, path)


def plot_load(run: studies.CaseRun, title: str, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(run.t, run.load_p_mw[0], label="Delta P_L (MW)")
    ax.plot(run.t, run.load_q_mvar[0], label="Delta Q_L (MVAr)")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    save_figure(fig, path)


def fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.3e}"
    return str(value)


def claims_table(metrics: dict[tuple[str, str], dict[str, np.ndarray]],
                 physics: str) -> list[dict]:
    """One row per claim under ``physics``: the paper's figures beside ours (mean over seeds,
    NaN ignored).

    ``paper`` is {"rhpc": ..., "traditional": ...} with None where the paper reports nothing.
    """
    rows = []
    for claim, mode, key, paper_rhpc, paper_trad, definition in CLAIMS:
        ours = {p: float(np.nanmean(metrics[(mode, p)][key])) for p in PROTOCOLS}
        rows.append({"claim": claim, "mode": mode, "physics": physics,
                     "paper": {"rhpc": paper_rhpc, "traditional": paper_trad},
                     "ours_rhpc": ours["rhpc"], "ours_traditional": ours["traditional"],
                     "definition": definition})
        if key == "overshoot_mw":
            ratio = ours["traditional"] / ours["rhpc"] if ours["rhpc"] > 0 else float("inf")
            rows.append({"claim": "recovery overshoot, relative to RHPC", "mode": mode,
                         "physics": physics,
                         "paper": {"rhpc": 1.0, "traditional": OVERSHOOT_RATIO_PAPER},
                         "ours_rhpc": 1.0, "ours_traditional": ratio,
                         "definition": "the traditional rule's overshoot over RHPC's"})
    return rows


def false_alarm_rows(mode: str, physics: str, rates: dict[str, dict[str, np.ndarray]]
                     ) -> list[dict]:
    """The detectors' false-alarm rates on attack-free runs, one row per detector."""
    return [{"claim": f"false-alarm rate without attack, {kind} detector (alarms per link-step)",
             "mode": mode, "physics": physics, "paper": {"rhpc": None, "traditional": None},
             "ours_rhpc": float(np.mean(rates["rhpc"][kind])),
             "ours_traditional": float(np.mean(rates["traditional"][kind])),
             "definition": FALSE_ALARM_DEFINITION}
            for kind in ("chi2", "cusum", "attention", "any")]


def claims_markdown(rows: list[dict], seeds: int) -> str:
    """One table, a column pair per physics model (the default first), and the definitions."""
    physics = list(dict.fromkeys(r["physics"] for r in rows))
    by_key = {(r["claim"], r["mode"], r["physics"]): r for r in rows}
    keys = list(dict.fromkeys((r["claim"], r["mode"]) for r in rows))
    head = "| claim | mode | paper, RHPC | paper, traditional |" + "".join(
        f" {ph}, RHPC | {ph}, traditional |" for ph in physics)
    lines = [head, "|---|---|---|---|" + "---|---|" * len(physics)]
    for claim, mode in keys:
        first = by_key[(claim, mode, physics[0])]
        cells = "".join(f" {fmt(by_key[(claim, mode, ph)]['ours_rhpc'])} | "
                        f"{fmt(by_key[(claim, mode, ph)]['ours_traditional'])} |"
                        for ph in physics if (claim, mode, ph) in by_key)
        lines.append(f"| {claim} | {mode} | {fmt(first['paper']['rhpc'])} | "
                     f"{fmt(first['paper']['traditional'])} |{cells}")
    lines += ["", f"Ours: mean over {seeds} seeds; '-': the paper reports no figure.", "",
              "Definitions (per seed, then the mean over seeds):", ""]
    seen = {"as above"}
    for claim in dict.fromkeys(r["claim"] for r in rows):
        definition = next(r["definition"] for r in rows if r["claim"] == claim)
        if definition not in seen:
            seen.add(definition)
            lines.append(f"- {claim}: {definition}.")
    return "\n".join(lines) + "\n"


def plot_dynamics(runs: dict[str, studies.CaseRun], mode: str, path: Path) -> None:
    """Seed 0, both protocols: the GFMs' P (the recovery and the islanded surge) and their
    frequency deviation."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for col, protocol in enumerate(PROTOCOLS):
        run = runs[protocol]
        gfm = np.flatnonzero(run.params.feeder.is_gfm)
        names = [run.cfg.dgs[i].name for i in gfm]
        for g, i in enumerate(gfm):
            axes[0, col].plot(run.t, run.p_mw[0, :, i], lw=1.2, label=names[g])
            axes[1, col].plot(run.t, run.freq_gfm_hz[0, :, g], lw=1.2, label=names[g])
        if not run.cfg.islanded:
            axes[0, col].plot(run.t, run.p_pcc_mw[0], "k--", lw=1, label="PCC")
        axes[0, col].set_title("RHPC" if protocol == "rhpc" else "traditional")
        axes[0, col].set_ylabel("GFM active power (MW)")
        axes[1, col].set_ylabel("GFM frequency deviation (Hz)")
        axes[1, col].set_xlabel("t (s)")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
            ax.axvline(run.load_drop_s, color="k", ls=":", lw=0.8)
        axes[0, col].legend(fontsize=7)
    fig.suptitle(f"{mode.replace('_', '-')}: GFM power and frequency (physics: dynamic)")
    save_figure(fig, path)


def run_physics(physics: str, seeds: list[int], predictor: str | None, out: Path,
                suffix: str) -> tuple[list[dict], list[dict]]:
    """The four case studies and the attack-free detector runs under ``physics``; figures.
    Returns the claims rows and the stability rows (Lemma 2 and Theorem 1 checked on the same
    case-study runs, :mod:`rhpc_env.lab.stability`; the figure of the islanded RHPC case for the
    unsuffixed physics)."""
    metrics, stab = {}, []
    for mode in MODES:
        runs = {}
        for protocol in PROTOCOLS:
            run = studies.run_case(studies.case_study_config(mode, protocol, physics=physics),
                                   seeds, predictor=predictor, recorder=stability.Recorder)
            runs[protocol] = run
            metrics[(mode, protocol)] = studies.case_metrics(run)
            an = stability.analyse(stability.case_trajectory(run, seeds))
            stab.append(stability.summarise(an))
            if protocol == "rhpc" and mode == "islanded" and not suffix:
                stability.plot(an, out / "stability_islanded_rhpc.png")
            label = "with activation (RHPC)" if protocol == "rhpc" else "without activation"
            plot_case(run, f"{mode.replace('_', '-')}, {label} (physics: {physics})",
                      out / f"{mode}_{protocol}{suffix}.png")
            if protocol == "rhpc" and not suffix:
                plot_load(run, f"total load fluctuation, {mode.replace('_', '-')}",
                          out / f"{mode}_load.png")
            band = np.mean(metrics[(mode, protocol)]["band_p_active"])
            print(f"{physics:12s} {mode:15s} {protocol:12s} active-DG P band {band:.3f}",
                  flush=True)
        if physics == "dynamic":
            plot_dynamics(runs, mode, out / f"{mode}_dynamics.png")
    rows = claims_table(metrics, physics)
    for mode in MODES:  # the detectors on attack-free runs, at their default thresholds
        rates = {p: studies.false_alarm_rates(studies.run_case(
            studies.case_study_config(mode, p, attack=None, physics=physics), seeds,
            predictor=predictor)) for p in PROTOCOLS}
        rows += false_alarm_rows(mode, physics, rates)
    return rows, stab


def stability_markdown(rows: list[dict], seeds: int) -> str:
    lines = [stability.format_table(rows), "",
             f"Seeds 0..{seeds - 1}, the paper's exponential FDI; mu_rho is the paper's "
             "Xi / (1 - sup rho), mu_2 = Xi / (1 - sup ||M_ess||_2) the valid one (inf: "
             "vacuous). Verdicts:", ""]
    for r in rows:
        name = " ".join(str(r[k]) for k in ("mode", "protocol", "physics"))
        lines.append(f"- **{name}**: " + "; ".join(stability.verdict(r)) + ".")
    return "\n".join(lines) + "\n"


def run(out: Path, seeds: int, predictor: str | None = None,
        physics: Sequence[str] = PHYSICS) -> None:
    """The case studies on seeds 0..``seeds`` - 1 under each of ``physics`` (the first gets the
    unsuffixed figures); writes the figures, the claims and the stability checks under ``out``
    (module doc) and prints the tables."""
    start = time.perf_counter()
    seed_list = list(range(seeds))
    rows, stab = [], []
    for i, ph in enumerate(dict.fromkeys(physics)):
        claims, checks = run_physics(ph, seed_list, predictor, out, "" if i == 0 else f"_{ph}")
        rows += claims
        stab += checks
    atomic_write_bytes(out / "claims.json", json.dumps(rows, indent=2).encode())
    atomic_write_bytes(out / "claims.md", claims_markdown(rows, seeds).encode())
    print(claims_markdown(rows, seeds))
    atomic_write_bytes(out / "stability.json", json.dumps(stab, indent=2).encode())
    atomic_write_bytes(out / "stability.md", stability_markdown(stab, seeds).encode())
    print(stability_markdown(stab, seeds))
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
