"""The physics of a secondary step behind one interface, and its one result type.

``../shared/DESIGN.md`` sections 2 and 2b. The simulator holds one :class:`Physics` (built by
:func:`make_physics` from ``physics:`` in the scenario) and calls it without knowing which:

* :class:`QuasiStatic` (``physics: quasi_static``): one power flow per step at the DGs'
  setpoints (:func:`rhpc_env.grid.powerflow.solve`), warm-started from the last voltages; the
  controller measures each DG's output.
* :class:`Dynamic` (``physics: dynamic``): the RMS model integrated over the step
  (:mod:`rhpc_env.grid.dynamics`), whose GFLs lag their commands inside it; the controller
  measures a GFM's filtered P_m, Q_m and a GFL's output.

Both return an :class:`Outcome`: the model's state (``.v`` the bus voltages, each model's warm
start), the network as a :class:`~rhpc_env.grid.powerflow.GridResult` and the outputs (B, N) the
controller's increments x are measured from. A member whose network solve failed keeps its last
good state (:meth:`Physics.keep`). What enters a step, the DG setpoints of the commanded
increments and the bus loads of the next step, is :func:`physics_inputs` (one compiled call).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple, Protocol

import numba
import numpy as np

from rhpc_env.config import ScenarioConfig
from rhpc_env.grid import dynamics
from rhpc_env.grid.dispatch import setpoint_row
from rhpc_env.grid.dynamics import DynamicModel, DynamicsState
from rhpc_env.grid.loads import bus_load_row
from rhpc_env.grid.powerflow import FeederModel, GridResult, solve


@dataclass(slots=True)
class FlowState:
    """The quasi-static model's state: the bus voltages (B, n_bus) complex (the warm start)."""

    v: np.ndarray


PhysicsState = FlowState | DynamicsState


class Outcome(NamedTuple):
    """What a physics call gives: the new state, the network and the measured outputs (B, N)."""

    state: PhysicsState
    grid: GridResult
    p_meas: np.ndarray
    q_meas: np.ndarray


class Physics(Protocol):
    """The physics of a step for B microgrids: loads (B, n_bus) and setpoints (B, N) in, an
    :class:`Outcome` out. ``lags_gfl``: the GFLs' outputs lag their commands inside the model
    (then ``control.gfl_x`` picks what a GFL's x is); ``x_is_command`` (N,) bool: the DGs whose
    x is their commanded increment s rather than measured (the GFLs under ``control.gfl_x:
    commanded`` where they lag)."""

    lags_gfl: bool
    x_is_command: np.ndarray

    def reset(self, p_load: np.ndarray, q_load: np.ndarray, p_set: np.ndarray,
              q_set: np.ndarray) -> Outcome:
        """The start of an episode at the loads and setpoints."""
        ...

    def step(self, state: PhysicsState, p_load: np.ndarray, q_load: np.ndarray,
             p_set: np.ndarray, q_set: np.ndarray) -> Outcome:
        """One secondary step from ``state``, loads and setpoints held over it."""
        ...

    def keep(self, ok: np.ndarray, new: PhysicsState, old: PhysicsState) -> PhysicsState:
        """``new``'s rows where ``ok`` (B,), ``old``'s elsewhere."""
        ...


@dataclass(frozen=True, eq=False)
class QuasiStatic:
    """The quasi-static model: one power flow per step (DESIGN.md 2)."""

    feeder: FeederModel
    lags_gfl: bool = False

    @cached_property
    def x_is_command(self) -> np.ndarray:
        """None: every DG's x is measured."""
        return np.zeros(self.feeder.n_dg, dtype=bool)

    def reset(self, p_load: np.ndarray, q_load: np.ndarray, p_set: np.ndarray,
              q_set: np.ndarray) -> Outcome:
        """The power flow at the start, from a flat start."""
        grid = solve(self.feeder, p_load, q_load, p_set, q_set)
        return Outcome(FlowState(grid.v_complex), grid, grid.p_dg_mw, grid.q_dg_mvar)

    def step(self, state: FlowState, p_load: np.ndarray, q_load: np.ndarray, p_set: np.ndarray,
             q_set: np.ndarray) -> Outcome:
        """The power flow at the step's loads and setpoints, warm-started from ``state.v``."""
        grid = solve(self.feeder, p_load, q_load, p_set, q_set, state.v)
        return Outcome(FlowState(grid.v_complex), grid, grid.p_dg_mw, grid.q_dg_mvar)

    def keep(self, ok: np.ndarray, new: FlowState, old: FlowState) -> FlowState:
        """``new``'s voltages where ``ok``, ``old``'s elsewhere."""
        return new if ok.all() else FlowState(np.where(ok[:, None], new.v, old.v))


@dataclass(frozen=True, eq=False)
class Dynamic:
    """The dynamic RMS model over the step (DESIGN.md 2b)."""

    model: DynamicModel
    x_is_command: np.ndarray  # (N,) bool: the GFLs under control.gfl_x: commanded, else none
    lags_gfl: bool = True

    def reset(self, p_load: np.ndarray, q_load: np.ndarray, p_set: np.ndarray,
              q_set: np.ndarray) -> Outcome:
        """The equilibrium of the setpoints; the GFLs measured at their commands ``p_set``."""
        state, grid = dynamics.initialise(self.model, p_load, q_load, p_set, q_set)
        return Outcome(state, grid, *self._measured(state, p_set, q_set))

    def step(self, state: DynamicsState, p_load: np.ndarray, q_load: np.ndarray,
             p_set: np.ndarray, q_set: np.ndarray) -> Outcome:
        """``dynamics.substeps`` sub-steps of the scheme."""
        state, grid = dynamics.step(self.model, state, p_load, q_load, p_set, q_set)
        return Outcome(state, grid, *self._measured(state, grid.p_dg_mw, grid.q_dg_mvar))

    def keep(self, ok: np.ndarray, new: DynamicsState, old: DynamicsState) -> DynamicsState:
        """``new``'s rows where ``ok``, ``old``'s elsewhere."""
        if ok.all():
            return new
        return DynamicsState(**{
            f.name: np.where(ok.reshape((-1,) + (1,) * (getattr(new, f.name).ndim - 1)),
                             getattr(new, f.name), getattr(old, f.name))
            for f in dataclasses.fields(DynamicsState)})

    def _measured(self, state: DynamicsState, p_dg: np.ndarray,
                  q_dg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, N) P and Q: the GFMs' filtered P_m, Q_m in their columns, ``p_dg`` / ``q_dg``
        in the others."""
        p, q = p_dg.copy(), q_dg.copy()
        p[:, self.model.gfm_dg] = state.p_m_mw
        q[:, self.model.gfm_dg] = state.q_m_mvar
        return p, q


@numba.njit(cache=True)
def physics_inputs(s_next, limits, p_prev, q_prev, path, k,
                   buses):  # pragma: no cover (compiled)
    """What enters the physics of step k -> k + 1, in one compiled call: the DG setpoints (B, N)
    of s(k+1) (B, N, 2), clipped and the GFLs lagged (``limits``:
    :func:`rhpc_env.grid.dispatch.setpoint_row`, from the last ones ``p_prev``, ``q_prev``), and
    the bus loads (B, n_bus) of step k + 1 of the total paths (B, T + 1, 2) (``buses``:
    :func:`rhpc_env.grid.loads.bus_load_row`); k (B,) int."""
    b, n, n_bus = p_prev.shape[0], p_prev.shape[1], buses[0].shape[0]
    p_out, q_out = np.empty((b, n)), np.empty((b, n))
    p_load, q_load = np.empty((b, n_bus)), np.empty((b, n_bus))
    for bb in range(b):
        setpoint_row(s_next, bb, limits, p_prev, q_prev, p_out, q_out)
        bus_load_row(path, k[bb] + 1, bb, buses, p_load, q_load)
    return p_out, q_out, p_load, q_load


def make_physics(cfg: ScenarioConfig, feeder: FeederModel) -> QuasiStatic | Dynamic:
    """The scenario's physics (``physics:``) on its feeder model."""
    if cfg.physics == "dynamic":
        commanded = cfg.control.gfl_x == "commanded"
        return Dynamic(dynamics.build_dynamics(cfg, feeder=feeder), ~feeder.is_gfm & commanded)
    return QuasiStatic(feeder)


__all__ = ["Dynamic", "FlowState", "GridResult", "Outcome", "Physics", "PhysicsState",
           "QuasiStatic", "make_physics", "physics_inputs"]
