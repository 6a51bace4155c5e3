"""The info of the envs: the nested dict of the spec, its flat form, and the renderer's rows.

Owns how an :class:`~rhpc_env.envs.state.EnvState` is reported: :func:`full_info` (every value an
array with the env axis B first, or env ``row``'s), :func:`flat_info` (one level deep, only numbers
and numpy arrays, for TorchRL, skrl and Tianshou), :func:`build_info` (by ``info`` mode,
:data:`rhpc_env.envs.options.INFO_MODES`), :func:`row_info` (one env of a batch info),
:func:`render_row` (what :mod:`rhpc_env.envs.render` records per step) and the link labels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rhpc_env.envs.params import EnvParams
from rhpc_env.envs.spec import TERM_NAMES
from rhpc_env.envs.state import EnvState


def full_info(params: EnvParams, state: EnvState, row: int | None = None) -> dict[str, Any]:
    """The batch info (every value an array with the env axis B first), or env ``row``'s
    (arrays of that env, scalars as Python bool / int / float / str); see the spec.

    Every array is new on each call or a view of arrays the sim made new on this step (the
    constant ones are copied), so info from different steps never shares memory. Under
    ``physics: dynamic`` "grid" also holds ``freq_hz``, ``delta_rad`` and
    ``current_limited`` (per GFM: frequency deviation, internal angle, current cap acting)
    and ``p_cmd_mw`` / ``q_cmd_mvar`` (per DG: the commands beside the measured outputs).
    """
    st, links = state.sim, state.links
    g = st.grid
    if row is None:
        r: Any = slice(0, params.num_envs)

        def scalar(v: np.ndarray) -> Any:
            return v[r]
    else:
        r = int(row)

        def scalar(v: np.ndarray) -> Any:
            return v[r].item()

    info = {
        "grid": {
            "vm_pu": g.vm_pu[r], "va_degree": g.va_degree[r],
            "p_dg_mw": g.p_dg_mw[r], "q_dg_mvar": g.q_dg_mvar[r],
            "dg_bus": params.dg_bus[r].copy(),
            "p_load_mw": g.p_load_mw[r], "q_load_mvar": g.q_load_mvar[r],
            "p_pcc_mw": scalar(g.p_pcc_mw), "q_pcc_mvar": scalar(g.q_pcc_mvar),
            "freq_dev_hz": scalar(g.freq_dev_hz), "converged": scalar(g.converged),
        },
        "x": st.x[r],
        "saturated": st.act[r] < 0.5,
        "alarms": links.any[r],
        "powerflow_converged": scalar(st.alive),
        "reward_terms": {k: scalar(v) for k, v in state.terms.items()},
        "k": scalar(st.k),
        "compromised": st.compromised[r].copy(),
        "phi": links.phi[r],
    }
    if st.dyn is not None:  # physics: dynamic
        info["grid"].update(
            freq_hz=st.dyn_out.freq_gfm_hz[r], delta_rad=st.dyn.delta_rad[r],
            p_cmd_mw=st.p_out[r], q_cmd_mvar=st.q_out[r],
            current_limited=st.dyn_out.current_limited[r])
    if params.suite is not None:
        info["attack"] = params.suite.names_array[state.kind] if row is None else \
            params.suite.names[state.kind[r]]
    return info


def flat_info(params: EnvParams, state: EnvState, row: int | None = None) -> dict[str, Any]:
    """The info of :func:`full_info` one level deep, with only numbers and numpy arrays.

    The nested dicts' entries become ``"<dict>.<key>"`` (``"grid.vm_pu"``,
    ``"reward_terms.band"``, in :data:`~rhpc_env.envs.spec.TERM_NAMES` order); the scripted
    attack's name becomes ``"attack_id"``, its index in ``core.suite.names``. An env's scalars
    are numpy scalars (``np.float64``, ``np.int64``, ``np.bool_``: every value has a ``dtype``,
    which TorchRL's info reader reads); the batch's values are arrays with the env axis first.
    The keys and their order are fixed at construction (the same at reset and at every step),
    which is what TorchRL's, skrl's and Tianshou's info readers need.
    """
    out: dict[str, Any] = {}
    for key, value in full_info(params, state, row).items():
        if key == "reward_terms":
            out.update((f"{key}.{k}", value[k]) for k in TERM_NAMES if k in value)
        elif isinstance(value, dict):
            out.update((f"{key}.{k}", v) for k, v in value.items())
        elif key == "attack":
            out["attack_id"] = state.kind.copy() if row is None else state.kind[row]
        else:
            out[key] = value
    if row is not None:
        for key, value in out.items():
            if not isinstance(value, np.ndarray):
                out[key] = np.asarray(value)[()]  # Python bool / int / float -> numpy
    return out


def build_info(params: EnvParams, state: EnvState, row: int | None = None,
               mode: str = "full") -> dict[str, Any]:
    """The info in ``mode``: "full" (:func:`full_info`), "flat" (:func:`flat_info`) or
    "minimal" (``{}``)."""
    if mode == "flat":
        return flat_info(params, state, row)
    if mode == "minimal":
        return {}
    return full_info(params, state, row)


def row_info(info: dict[str, Any], row: int) -> dict[str, Any]:
    """One env's info from a batch info: arrays indexed at ``row``, scalars as Python types."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if isinstance(value, dict):
            out[key] = row_info(value, row)
        else:
            v = value[row]
            out[key] = v.item() if isinstance(v, np.generic) else v
    return out


def render_row(params: EnvParams, state: EnvState, row: int = 0) -> dict[str, Any]:
    """What the renderer records for env ``row`` at the current step."""
    st, links = state.sim, state.links
    recv, send = params.link_recv, params.link_send
    return {
        "t": float(st.k[row] * params.dt),
        "x": st.x[row].copy(),
        "p_dg_mw": st.grid.p_dg_mw[row].copy(),
        "q_dg_mvar": st.grid.q_dg_mvar[row].copy(),
        "weights": links.weights[row][recv, send],
        "alarms": links.any[row][recv, send],
        "compromised": st.compromised[row][recv, send],
    }


def link_labels(params: EnvParams) -> list[str]:
    """'DGj->DGi' for every defender link l."""
    names = params.names
    return [f"{names[j]}->{names[i]}"
            for i, j in zip(params.link_recv, params.link_send, strict=True)]


def slot_labels(params: EnvParams, state: EnvState, row: int = 0) -> list[str]:
    """'DGj->DGi' for every attacker slot of env ``row`` ('-' for an invalid slot)."""
    names, slots = params.names, state.slots
    return [f"{names[j]}->{names[i]}" if v else "-" for i, j, v in zip(
        slots.recv[row], slots.send[row], slots.valid[row], strict=True)]


__all__ = ["build_info", "flat_info", "full_info", "link_labels", "render_row", "row_info",
           "slot_labels"]
