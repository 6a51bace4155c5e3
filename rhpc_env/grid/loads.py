"""Load fluctuation profiles Delta P_L(k), Delta Q_L(k) and their spread over the load buses.

A profile is sampled once per episode into a (n_steps + 1, 2) array of total fluctuations
(MW, MVAr) from the episode's own generator, so that a batch member's draws do not depend on the
other members (one seed, one trajectory, alone or in a batch). Past the sampled horizon the last
value is held.

* ``ramp``: piecewise-linear breakpoints (t, dP, dQ), the paper-style case-study profiles.
* ``ou``: Ornstein-Uhlenbeck, x(k+1) = x(k) + clip(-theta x dt + sigma sqrt(dt) n(k), +-max_step);
  the clip is the paper's Assumption 1 (bounded load rate).
* ``ramp+ou``: the two summed (Assumption 1 then holds with the ramp's slope added).
* ``csv``: a file whose header names the columns ``t_s``, ``dp_mw``, ``dq_mvar`` (any order),
  linearly interpolated.
* ``none``: zero.

The total is spread over the buses in proportion to their forecast base load (P by the P share,
Q by the Q share), as the paper's single aggregate Delta P_L implies: :class:`BusLoads` (one
compiled call for a batch; its row, :func:`bus_load_row`, runs inside the simulator's per-step
kernel) and :func:`spread` (numpy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numba
import numpy as np

from rhpc_env.config import ConfigError, LoadConfig, OUConfig


def ramp_profile(points: tuple[tuple[float, float, float], ...], times: np.ndarray) -> np.ndarray:
    """(len(times), 2) piecewise-linear interpolation of (t, dP, dQ) breakpoints, held outside."""
    pts = np.asarray(points, dtype=float)
    return np.stack([np.interp(times, pts[:, 0], pts[:, 1]),
                     np.interp(times, pts[:, 0], pts[:, 2])], axis=-1)


def ou_profile(ou: OUConfig, n_steps: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """(n_steps + 1, 2) bounded-rate Ornstein-Uhlenbeck path starting at 0."""
    sigma = np.array([ou.sigma_p_mw, ou.sigma_q_mvar])
    cap = np.array([ou.max_step_p_mw, ou.max_step_q_mvar])
    noise = rng.standard_normal((n_steps, 2)) * sigma * math.sqrt(dt)
    out = np.zeros((n_steps + 1, 2))
    for k in range(n_steps):
        out[k + 1] = out[k] + np.clip(-ou.theta_per_s * out[k] * dt + noise[k], -cap, cap)
    return out


CSV_COLUMNS = ("t_s", "dp_mw", "dq_mvar")


def read_csv_profile(path: str | Path) -> np.ndarray:
    """(n, 3) rows (t_s, dp_mw, dq_mvar) of a CSV profile, its columns found by the header's
    names (in any order), validated."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"load.csv_path: file {str(path)!r} does not exist")
    with path.open() as f:
        header = [name.strip() for name in f.readline().split(",")]
    if sorted(header) != sorted(CSV_COLUMNS):
        raise ConfigError(f"load.csv_path: {path} needs a header line naming the columns "
                          f"{','.join(CSV_COLUMNS)} (in any order), got {','.join(header)!r}")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                          usecols=[header.index(name) for name in CSV_COLUMNS])
    except ValueError as err:
        raise ConfigError(f"load.csv_path: {path} is not numeric CSV: {err}") from err
    if len(data) < 1:
        raise ConfigError(f"load.csv_path: {path} has a header but no rows")
    if not np.isfinite(data).all():
        raise ConfigError(f"load.csv_path: {path} holds non-finite values")
    if np.any(np.diff(data[:, 0]) <= 0):
        raise ConfigError(f"load.csv_path: {path} times must be strictly increasing")
    return data


class LoadProfile:
    """Samples the total fluctuation path of one episode for a :class:`LoadConfig`."""

    def __init__(self, load: LoadConfig, dt: float) -> None:
        self.config = load
        self.dt = dt
        self._csv = read_csv_profile(load.csv_path) if load.profile == "csv" else None

    def sample(self, n_steps: int, rng: np.random.Generator) -> np.ndarray:
        """(n_steps + 1, 2) total (dP_MW, dQ_MVAr) at k = 0..n_steps."""
        times = np.arange(n_steps + 1) * self.dt
        profile = self.config.profile
        out = np.zeros((n_steps + 1, 2))
        if profile in ("ramp", "ramp+ou"):
            out += ramp_profile(self.config.ramp.points, times)
        if profile in ("ou", "ramp+ou"):
            out += ou_profile(self.config.ou, n_steps, self.dt, rng)
        if self._csv is not None:
            out += ramp_profile(tuple(map(tuple, self._csv)), times)
        return out


def spread(
    total: np.ndarray, base_p: np.ndarray, base_q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-bus loads (..., n_bus) from totals (..., 2): base plus the total split by base share."""
    share_p = base_p / base_p.sum()
    share_q = base_q / base_q.sum()
    return (base_p + total[..., :1] * share_p, base_q + total[..., 1:2] * share_q)


@dataclass(frozen=True, eq=False)
class BusLoads:
    """The forecast load per bus (n_bus,) and each bus's share of the total fluctuation."""

    base_p: np.ndarray  # MW
    share_p: np.ndarray
    base_q: np.ndarray  # MVAr
    share_q: np.ndarray

    @classmethod
    def from_base(cls, base_p: np.ndarray, base_q: np.ndarray) -> BusLoads:
        """Shares in proportion to the base loads."""
        return cls(base_p, base_p / base_p.sum(), base_q, base_q / base_q.sum())

    @cached_property
    def packed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(base_p, share_p, base_q, share_q), as :func:`bus_load_row` takes them."""
        return self.base_p, self.share_p, self.base_q, self.share_q

    def at(self, path: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bus loads (B, n_bus) P and Q at ``step`` (B,) int of the total paths (B, T + 1, 2),
        held past their end."""
        return _bus_loads(path, step, self.packed)


@numba.njit(cache=True)
def bus_load_row(path, step, bb, buses, p_load, q_load):  # pragma: no cover (compiled)
    """Row bb of the bus loads (B, n_bus): the forecast plus member bb's total fluctuation at
    ``step`` (an int, held past the path's end) spread by share; ``buses``:
    :attr:`BusLoads.packed`."""
    base_p, share_p, base_q, share_q = buses
    t = min(step, path.shape[1] - 1)
    for j in range(base_p.shape[0]):
        p_load[bb, j] = base_p[j] + path[bb, t, 0] * share_p[j]
        q_load[bb, j] = base_q[j] + path[bb, t, 1] * share_q[j]


@numba.njit(cache=True)
def _bus_loads(path, step, buses):  # pragma: no cover (compiled)
    """Every row of :func:`bus_load_row`."""
    b, n_bus = path.shape[0], buses[0].shape[0]
    p_load = np.empty((b, n_bus))
    q_load = np.empty((b, n_bus))
    for bb in range(b):
        bus_load_row(path, step[bb], bb, buses, p_load, q_load)
    return p_load, q_load
