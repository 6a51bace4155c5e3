"""The time-scale separation the packaged scenarios are built on (rhpc_env.lab.timescales,
train/timescales.py)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rhpc_env.config import load_config
from rhpc_env.lab import timescales

ROOT = Path(__file__).resolve().parent.parent


def test_settling_time_of_a_first_order_step():
    """y = 1 - exp(-t / tau) from t0 on: 2 % settling at ln(50) tau (to the sample)."""
    t = np.arange(0.0, 3.0, 0.01)
    tau, t0 = 0.1, 0.5
    y = np.where(t >= t0, 1.0 - np.exp(-(t - t0) / tau), 0.0)[:, None]
    assert timescales.settling_time(t, y, t0) == pytest.approx(np.log(50) * tau, abs=0.011)
    assert timescales.settling_time(t, np.zeros((t.size, 2)), t0) == 0.0


def test_variant_config_takes_the_fewest_substeps_the_scheme_allows():
    base = load_config("islanded")
    assert timescales.variant_config(base, 0.3, 0.05, 0.05).dynamics.substeps == 1
    fast = timescales.variant_config(base, 0.1, 0.02, 0.02)
    assert fast.dynamics.substeps == 3 and fast.control.c == 0.1  # h <= 0.2 tau with rk4


def test_packaged_secondary_is_several_times_slower_than_the_primary():
    """The default c, tau_f, tau_gfl: the consensus settles at least 3 times slower than the
    primary layer (measured 0.90 s against 0.20 s); c = 0.3 (the first default) inverts it."""
    cfg = load_config("islanded")
    primary, secondary = (timescales.primary_settling(cfg), timescales.secondary_settling(cfg))
    assert secondary >= 3 * primary, (primary, secondary)
    fast = timescales.variant_config(cfg, 0.3, cfg.dynamics.tau_f_s, cfg.dynamics.tau_gfl_s)
    assert timescales.secondary_settling(fast) < timescales.primary_settling(fast)


def test_script_checks_its_flags():
    """train/timescales.py is a command line over the library: --help, and --seeds < 1 refused."""
    script = str(ROOT / "train" / "timescales.py")
    out = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--seeds" in out.stdout
    bad = subprocess.run([sys.executable, script, "--seeds", "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--seeds must be >= 1, got 0" in bad.stderr
