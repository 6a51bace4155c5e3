"""Network factory: a fresh pandapower net of the scenario's microgrid.

``make_net(cfg)`` follows pandapower's ``networks`` style (a function that builds a new net each
call). The feeder is ``case33bw`` (12.66 kV, 3.715 MW / 2.300 MVAr, its five tie lines open), the
forecast load scaled by ``network.load_scale``, and one static generator per DG (named as in the
config, ``type`` ``"GFM"`` or ``"GFL"``, at its tertiary setpoint, with its limits).

The slack element is an ``ext_grid``:

* grid-connected: the PCC at bus 0 (named ``"PCC"``) with the main grid behind it;
* islanded: there is no PCC. The ``ext_grid`` sits at the reference GFM's bus (named
  ``"<DG> reference"``): it is that inverter's voltage source and carries the part of its output
  above its setpoint (its droop share of the mismatch), so the GFM's output is sgen + ext_grid.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import pandapower as pp
import pandapower.networks as pn

from rhpc_env.config import ScenarioConfig

if TYPE_CHECKING:  # the dynamics module imports the power flow, which needs nothing from here
    from rhpc_env.grid.dynamics import DynamicModel, DynamicsOutput

OPF_UNBOUNDED_MW = 10.0  # bound that stands for "unbounded" where the OPF needs a finite one


def make_net(cfg: ScenarioConfig) -> pp.pandapowerNet:
    """A new pandapower net of the scenario's feeder, DGs and slack element."""
    net = pn.case33bw()
    net.load["p_mw"] *= cfg.network.load_scale
    net.load["q_mvar"] *= cfg.network.load_scale
    net.ext_grid.drop(net.ext_grid.index, inplace=True)
    for dg in cfg.dgs:
        (p_lo, p_hi), (q_lo, q_hi) = dg.p_limits, dg.q_limits
        pp.create_sgen(
            net, dg.bus, p_mw=dg.p_mw, q_mvar=dg.q_mvar, name=dg.name, type=dg.kind.upper(),
            controllable=True, min_p_mw=_finite(p_lo), max_p_mw=_finite(p_hi),
            min_q_mvar=_finite(q_lo), max_q_mvar=_finite(q_hi),
        )
    vm = cfg.network.slack_vm_pu
    if cfg.islanded:
        ref = cfg.dgs[cfg.reference_index]
        pp.create_ext_grid(net, ref.bus, vm_pu=vm, name=f"{ref.name} reference")
    else:
        pp.create_ext_grid(net, 0, vm_pu=vm, name="PCC")
    return net


def _finite(value: float) -> float:
    return max(-OPF_UNBOUNDED_MW, min(OPF_UNBOUNDED_MW, value)) if math.isinf(value) else value


def gfm_source_net(
    cfg: ScenarioConfig, model: DynamicModel, behind_x_c: bool = True
) -> tuple[pp.pandapowerNet, list[int]]:
    """:func:`make_net`'s feeder as the dynamic model's network for pandapower: its slack
    removed, the GFM sgens at 0, the PCC an ext_grid at ``network.slack_vm_pu`` (grid-connected)
    and one ext_grid per GFM (their indices returned, to be set per state): with
    ``behind_x_c`` at an internal bus behind an impedance j X_c (set it to E), else at the
    GFM's own bus (set it to the bus voltage)."""
    net = make_net(cfg)
    net.ext_grid.drop(net.ext_grid.index, inplace=True)
    net.sgen.loc[model.gfm_dg, ["p_mw", "q_mvar"]] = 0.0
    if not model.islanded:
        pp.create_ext_grid(net, model.slack, vm_pu=cfg.network.slack_vm_pu, va_degree=0.0)
    grids = []
    for g, i in enumerate(model.gfm_dg):
        bus = cfg.dgs[i].bus
        if behind_x_c:
            inner = pp.create_bus(net, vn_kv=net.bus.vn_kv.iloc[0])
            pp.create_impedance(net, inner, bus, rft_pu=0.0, xft_pu=model.x_c[g],
                                sn_mva=net.sn_mva)
            bus = inner
        grids.append(pp.create_ext_grid(net, bus))
    return net, grids


def write_gfm_source_row(
    net: pp.pandapowerNet, model: DynamicModel, p_load: np.ndarray, q_load: np.ndarray,
    out: DynamicsOutput, row: int,
) -> None:
    """Row ``row``'s loads (B, n_bus) and GFL injections (from ``out``) into a
    :func:`gfm_source_net`."""
    net.load["p_mw"] = p_load[row, net.load.bus.values]
    net.load["q_mvar"] = q_load[row, net.load.bus.values]
    net.sgen.loc[model.gfl_dg, "p_mw"] = out.p_dg_mw[row, model.gfl_dg]
    net.sgen.loc[model.gfl_dg, "q_mvar"] = out.q_dg_mvar[row, model.gfl_dg]
