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

The dynamic model's image for pandapower (the GFMs as sources) is
:func:`rhpc_env.grid.dynamics.gfm_source_net`, beside the model it mirrors.
"""

from __future__ import annotations

import math

import pandapower as pp
import pandapower.networks as pn

from rhpc_env.config import ScenarioConfig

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
