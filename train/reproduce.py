"""Reproduce the paper's four case studies, their figures and the claims table in one command.

    python train/reproduce.py [--out results/reproduce] [--seeds 5] [--predictor lstm]

Grid-connected and islanded, each with the activation function (RHPC) and without (traditional),
under the paper's mixed faults: delays up to 20 ms, packet loss alpha = 0.1, an exponentially
unbounded FDI from t = 2 s on a randomly chosen incoming link of every node (f = 1), on fixed
seeds. Writes, under ``--out``:

* ``<mode>_<protocol>.png``: P and Q outputs, standardized P and Q increments (seed 0), like the
  paper's Figs. 5-6 and 8-9; ``<mode>_load.png``: the total load fluctuation (Figs. 4, 7);
* ``claims.json`` (rows with keys claim, mode, paper, ours_rhpc, ours_traditional) and
  ``claims.md``: every figure the case studies report beside ours (mean over seeds).

Files are written atomically (write, then rename).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rhpc_env import studies  # noqa: E402
from rhpc_env.atomic import atomic_save, atomic_write_bytes  # noqa: E402

MODES = ("grid_connected", "islanded")
PROTOCOLS = ("rhpc", "traditional")

# (claim, mode, metric, the paper's figure for RHPC and for traditional; None: not reported).
CLAIMS = [
    ("active-DG P error band", "grid_connected", "band_p_active", 0.09, 0.41),
    ("active-DG Q error band", "grid_connected", "band_q_active", 0.37, None),
    ("active-DG P error band", "islanded", "band_p_active", 0.15, 0.68),
    ("active-DG Q error band", "islanded", "band_q_active", None, 0.73),
    ("GFM-only Q sync error (paper: < 0.036)", "islanded", "gfm_sync_q", 0.036, None),
    ("GFM-only P sync error", "islanded", "gfm_sync_p", None, None),
    ("recovery overshoot after t = 4 s, GFM units (MW)", "grid_connected", "overshoot_mw",
     None, None),
    ("all-DG P error band in the last 0.5 s (recovered?)", "grid_connected", "band_p_all_end",
     None, None),
    ("all-DG P error band in the last 0.5 s (recovered?)", "islanded", "band_p_all_end",
     None, None),
    ("all-DG P error band", "grid_connected", "band_p_all", None, None),
    ("all-DG P error band", "islanded", "band_p_all", None, None),
    ("max |GFL setpoint increment| (wind-up)", "grid_connected", "gfl_state_max", None, None),
    ("max |GFL setpoint increment| (wind-up)", "islanded", "gfl_state_max", None, None),
    ("steps with a GFL state outside X_i", "grid_connected", "gfl_state_violations", 0, None),
    ("steps with a GFL state outside X_i", "islanded", "gfl_state_violations", 0, None),
    ("steps with a GFL output outside its limits", "grid_connected", "gfl_output_violations",
     0, 0),
    ("steps with a GFL output outside its limits", "islanded", "gfl_output_violations", 0, 0),
    ("reference tracking error", "islanded", "tracking_error", None, None),
    ("max |frequency deviation| (Hz)", "islanded", "freq_dev_max_hz", None, None),
    ("min GFM active power (MW)", "islanded", "gfm_p_min_mw", None, None),
    ("FDI detection rate", "islanded", "detection_rate", None, None),
    ("false-alarm rate (per honest link-step)", "islanded", "false_alarm_rate", None, None),
    ("time to detect (s)", "islanded", "time_to_detect_s", None, None),
]
OVERSHOOT_RATIO_PAPER = 3.8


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


def claims_table(metrics: dict[tuple[str, str], dict[str, np.ndarray]]) -> list[dict]:
    """One row per claim: the paper's figures beside ours (mean over seeds, NaN ignored).

    ``paper`` is {"rhpc": ..., "traditional": ...} with None where the paper reports nothing.
    """
    rows = []
    for claim, mode, key, paper_rhpc, paper_trad in CLAIMS:
        ours = {p: float(np.nanmean(metrics[(mode, p)][key])) for p in PROTOCOLS}
        rows.append({"claim": claim, "mode": mode,
                     "paper": {"rhpc": paper_rhpc, "traditional": paper_trad},
                     "ours_rhpc": ours["rhpc"], "ours_traditional": ours["traditional"]})
        if key == "overshoot_mw":
            ratio = ours["traditional"] / ours["rhpc"] if ours["rhpc"] > 0 else float("inf")
            rows.append({"claim": "recovery overshoot, relative to RHPC", "mode": mode,
                         "paper": {"rhpc": 1.0, "traditional": OVERSHOOT_RATIO_PAPER},
                         "ours_rhpc": 1.0, "ours_traditional": ratio})
    return rows


def claims_markdown(rows: list[dict], seeds: int) -> str:
    lines = [
        "| claim | mode | paper, RHPC | paper, traditional | ours, RHPC | ours, traditional |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['claim']} | {r['mode']} | {fmt(r['paper']['rhpc'])} | "
                     f"{fmt(r['paper']['traditional'])} | {fmt(r['ours_rhpc'])} | "
                     f"{fmt(r['ours_traditional'])} |")
    lines.append("")
    lines.append(f"Ours: mean over {seeds} seeds; '-': the paper reports no figure.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/reproduce"))
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 per case")
    parser.add_argument("--predictor", choices=["hold", "lstm"], default=None,
                        help="packet-loss predictor (default: the config's)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.out.is_file():
        parser.error(f"--out must be a folder, got the file {str(args.out)!r}")
    warnings.filterwarnings("ignore", message=".*numba.*")
    start = time.perf_counter()
    seeds = list(range(args.seeds))
    metrics = {}
    for mode in MODES:
        for protocol in PROTOCOLS:
            run = studies.run_case(studies.case_study_config(mode, protocol), seeds,
                                   predictor=args.predictor)
            metrics[(mode, protocol)] = studies.case_metrics(run)
            label = "with activation (RHPC)" if protocol == "rhpc" else "without activation"
            plot_case(run, f"{mode.replace('_', '-')}, {label}",
                      args.out / f"{mode}_{protocol}.png")
            if protocol == "rhpc":
                plot_load(run, f"total load fluctuation, {mode.replace('_', '-')}",
                          args.out / f"{mode}_load.png")
            band = np.mean(metrics[(mode, protocol)]["band_p_active"])
            print(f"{mode:15s} {protocol:12s} active-DG P band {band:.3f}", flush=True)
    rows = claims_table(metrics)
    for mode in MODES:  # the detectors on attack-free runs, at their default thresholds
        rates = {p: studies.false_alarm_rates(studies.run_case(
            studies.case_study_config(mode, p, attack=None), seeds, predictor=args.predictor))
            for p in PROTOCOLS}
        for kind in ("chi2", "cusum", "attention", "any"):
            rows.append({"claim": f"false-alarm rate without attack, {kind} detector "
                                  "(alarms per link-step)", "mode": mode,
                         "paper": {"rhpc": None, "traditional": None},
                         "ours_rhpc": float(np.mean(rates["rhpc"][kind])),
                         "ours_traditional": float(np.mean(rates["traditional"][kind]))})
    atomic_write_bytes(args.out / "claims.json", json.dumps(rows, indent=2).encode())
    atomic_write_bytes(args.out / "claims.md", claims_markdown(rows, len(seeds)).encode())
    print(claims_markdown(rows, len(seeds)))
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
