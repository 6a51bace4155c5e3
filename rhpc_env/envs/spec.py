"""The spec of the spaces as data: the observation layouts, the action maps, the reward terms.

Owns what an observation index means: :data:`OBSERVATIONS` lists, per role, the groups of the
vector (slots, links, nodes, global features) and each feature's width, bounds and meaning,
with the item counts as symbols (S slots, N DGs, E links). :func:`build_layout` instantiates a
layout for a constructed env (bounds per index, feature indices); :func:`markdown_table`
renders the symbolic layout as the tables of the spec, the docstring of
:class:`rhpc_env.envs.parallel.RHPCParallelEnv` (a test compares the two, so they cannot drift);
:func:`spec_table` prints a constructed env's layout. Also here: the defender's action map
(:func:`action_to_sigma` and its inverse), the attacker's action forms, the reward terms' names
and the clips of features, terms and injections. Nothing here imports the simulator.
"""

from __future__ import annotations

import textwrap
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

ROLES = ("attacker", "defender")
OBS_CLIP = 1e6
"""Observation features are clipped to [-OBS_CLIP, OBS_CLIP] (NaN -> 0)."""
TERM_CLIP = 10.0
"""Every non-negative reward term is clipped to [0, TERM_CLIP] (NaN -> TERM_CLIP)."""
PHI_CAP = 1e15
"""The learned attacker's injection is clipped to +-PHI_CAP (x units)."""
TERM_NAMES = ("damage", "own_alarms", "energy", "band", "tracking", "freq", "false_alarms")
"""Every reward term, in the (stable) order of the flat info."""
DEFENDER_TERMS = ("band", "tracking", "freq", "false_alarms")
"""The terms of every step; a learning attacker adds ``damage``, ``own_alarms`` and ``energy``."""
INJECTION_FORMS = {"direct": 0, "rate": 1, "hold": 2}
"""The attacker's action forms (see the ParallelEnv docstring) and their kernel codes."""


@dataclass(frozen=True)
class Field:
    """One feature of an observation item: ``width`` values in [low, high] (``binary``: 0 or 1)."""

    name: str
    width: int
    low: float
    high: float
    meaning: str
    binary: bool = False


@dataclass(frozen=True)
class GroupSpec:
    """``count`` items (a symbol: "S", "N", "E", or "1" for global features) of ``fields``,
    item ``item`` (its index variable in the tables); ``full_only``: only with the attacker's
    ``knowledge="full"``."""

    name: str
    count: str
    item: str
    fields: tuple[Field, ...]
    full_only: bool = False

    @property
    def item_width(self) -> int:
        """Values per item."""
        return sum(f.width for f in self.fields)


@dataclass(frozen=True)
class Group:
    """``count`` consecutive items (slots, links, nodes; 1 for global features) of the same
    ``fields``, starting at index ``start`` of the observation vector."""

    name: str
    count: int
    fields: tuple[Field, ...]
    start: int

    @property
    def item_width(self) -> int:
        """Values per item."""
        return sum(f.width for f in self.fields)

    @property
    def stop(self) -> int:
        """One past the group's last index."""
        return self.start + self.count * self.item_width


@dataclass(frozen=True)
class Layout:
    """A constructed env's observation layout: its groups, per-index bounds (float64, the
    float32 space's bounds) and {feature name: indices} (see ``RHPCCore.obs_indices``)."""

    groups: tuple[Group, ...]
    low: np.ndarray
    high: np.ndarray
    index: Mapping[str, np.ndarray]


_BIG = OBS_CLIP


def _flag(name: str, meaning: str) -> Field:
    return Field(name, 1, 0.0, 1.0, meaning, binary=True)


LINK = (
    _flag("fresh", "a packet arrived on the link this step"),
    Field("chi2", 1, 0.0, _BIG, "chi-square statistic sum_m (r_m / std_m)^2 of the link"),
    Field("cusum", 1, 0.0, _BIG, "CUSUM statistic g of the link"),
    Field("weight", 1, 0.0, 1.0, "attention weight a_ij of the link"),
    _flag("alarm_chi2", "chi-square alarm on the link this step"),
    _flag("alarm_cusum", "CUSUM alarm on the link this step"),
    _flag("alarm_attention", "attention-weight alarm on the link this step"),
)
LINK_FIELDS = tuple(f.name for f in LINK)
"""The per-link features, in this order, of an attacker slot (after sent, received, phi) and of
a defender link."""
TIME = (
    Field("time", 1, 0.0, 1.0, "k / T"),
    _flag("active", "injections act at the next step (k dt >= fdi.start_s)"),
)

OBSERVATIONS: dict[str, tuple[GroupSpec, ...]] = {
    "attacker": (
        GroupSpec("slot", "S", "s", (
            Field("sent", 2, -_BIG, _BIG, "true value x_j(k - tau) of the last packet "
                  "delivered on slot s (P, Q), before phi"),
            Field("received", 2, -_BIG, _BIG, "what the receiver got on slot s (sent + phi)"),
            Field("phi", 2, -_BIG, _BIG, "current injection phi / phi_max (P, Q); in hold "
                  "form received - sent, over phi_max"),
            *LINK,
            _flag("valid", "slot s is a compromised link"),
        )),
        GroupSpec("global", "1", "", TIME),
        GroupSpec("node", "N", "i", (
            Field("x", 2, -_BIG, _BIG, "DG i's standardized increment x_i (P, Q)"),
            Field("activation", 2, 0.0, 1.0, "DG i's activation flags a^ac_i (P, Q)",
                  binary=True),
        ), full_only=True),
        GroupSpec("reference", "1", "", (
            Field("ref", 2, -_BIG, _BIG, "SCADA reference Delta x^ref (P, Q)"),
        ), full_only=True),
    ),
    "defender": (
        GroupSpec("node", "N", "i", (
            Field("x", 2, -_BIG, _BIG, "DG i's standardized increment x_i (P, Q)"),
            Field("spread", 2, 0.0, _BIG, "max - min over x_i and the values DG i used for "
                  "its neighbours this step (P, Q)"),
            Field("activation", 2, 0.0, 1.0, "a^ac_i (P, Q); 0 = the GFL is saturated",
                  binary=True),
        )),
        GroupSpec("global", "1", "", (
            Field("ref", 2, -_BIG, _BIG, "SCADA reference Delta x^ref (P, Q)"),
            Field("freq", 1, -_BIG, _BIG, "frequency deviation / freq_scale_hz"),
        )),
        GroupSpec("link", "E", "l", LINK),
        GroupSpec("time", "1", "", TIME),
    ),
}
"""The observation layouts, item-major (the features of item 0, then of item 1, ...)."""


def groups_of(role: str, full_knowledge: bool = False) -> tuple[GroupSpec, ...]:
    """``role``'s groups (the attacker's ``full_only`` ones only with ``full_knowledge``)."""
    return tuple(g for g in OBSERVATIONS[role] if full_knowledge or not g.full_only)


def build_layout(role: str, sizes: Mapping[str, int], full_knowledge: bool = False) -> Layout:
    """``role``'s layout for the item counts ``sizes`` ({"S": ..., "N": ..., "E": ...}):
    groups, per-index bounds and {field name: index array (count, width), squeezed}."""
    groups, lows, highs, index = [], [], [], {}
    start = 0
    for spec in groups_of(role, full_knowledge):
        count = 1 if spec.count == "1" else int(sizes[spec.count])
        g = Group(spec.name, count, spec.fields, start)
        groups.append(g)
        lows.append(np.tile(np.concatenate([np.full(f.width, f.low) for f in spec.fields]), count))
        highs.append(np.tile(np.concatenate([np.full(f.width, f.high) for f in spec.fields]),
                             count))
        offset = 0
        for f in spec.fields:
            idx = (start + np.arange(count)[:, None] * g.item_width + offset
                   + np.arange(f.width)[None, :])
            if f.width == 1:
                idx = idx[:, 0]
            index[f.name] = idx[0] if count == 1 else idx
            offset += f.width
        start = g.stop
    return Layout(tuple(groups), np.concatenate(lows), np.concatenate(highs), index)


def spec_table(layout: Layout | object, role: str | None = None) -> str:
    """A plain-text table of a constructed layout (groups, fields, bounds, meaning); also
    ``spec_table(core, role)`` for ``core.layouts[role]``."""
    groups = layout.groups if isinstance(layout, Layout) else layout.layouts[role].groups
    lines = []
    for g in groups:
        items = f"{g.count} x {g.item_width}" if g.count > 1 else f"{g.item_width}"
        lines.append(f"[{g.start}, {g.stop}) {g.name}: {items} values")
        offset = 0
        for f in g.fields:
            at = f"+{offset}" if f.width == 1 else f"+{offset}..{offset + f.width - 1}"
            lines.append(f"    {at:<8} {f.name:<16} [{f.low:g}, {f.high:g}]  {f.meaning}")
            offset += f.width
    return "\n".join(lines)


def _number(x: float) -> str:
    return f"{x:g}".replace("e+0", "e").replace("e+", "e")


def _range(f: Field) -> str:
    if f.binary:
        return "{0, 1}"
    if f.low == -f.high:
        return f"+-{_number(f.high)}"
    return f"[{_number(f.low)}, {_number(f.high)}]"


def _symbolic(terms: dict[str, int], constant: int) -> str:
    """``14 S + 4 N + 2`` from {"S": 14, "N": 4} and 2 ("0" when empty)."""
    parts = [f"{c} {s}" for s, c in terms.items()] + ([str(constant)] if constant else [])
    return " + ".join(parts) or "0"


def _index_texts(role: str) -> list[tuple[str, Field, bool]]:
    """(symbolic first index, field, full_only) of every field of ``role`` with full knowledge."""
    rows, terms, constant = [], {}, 0
    for spec in groups_of(role, True):
        start, offset = _symbolic(terms, constant), 0
        for f in spec.fields:
            at = f"{offset}" if f.width == 1 else f"{offset}..{offset + f.width - 1}"
            if spec.count == "1":
                text = at if start == "0" else f"{start} + {at}"
            else:
                base = f"{spec.item_width} {spec.item}"
                text = f"{base} + {at}" if start == "0" else f"{start} + {base} + {at}"
            rows.append((text, f, spec.full_only))
            offset += f.width
        if spec.count == "1":
            constant += spec.item_width
        else:
            terms[spec.count] = terms.get(spec.count, 0) + spec.item_width
    return rows


_KEEP = "\xa0"  # a space that textwrap keeps: "(P, Q)" is never split
TABLE_WIDTH = 96
"""Characters per line of :func:`markdown_table` (the docstring's 4 of indent make 100)."""


def markdown_table(role: str) -> str:
    """``role``'s observation layout as the spec's markdown table: symbolic index, name, range
    and meaning (wrapped; the knowledge="full" features marked "(full)")."""
    rows = [(text, f.name, _range(f), ("(full) " if full else "") + f.meaning)
            for text, f, full in _index_texts(role)]
    header = ("index", "name", "range", "meaning")
    widths = [max(len(r[c]) for r in [*rows, header]) for c in range(3)]
    meaning_width = TABLE_WIDTH - sum(widths) - 3 * 3 - 4
    widths.append(meaning_width)

    def line(cells: tuple[str, ...]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    out = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    for text, name, rng, meaning in rows:
        wrapped = [w.replace(_KEEP, " ") for w in
                   textwrap.wrap(meaning.replace("(P, Q)", f"(P,{_KEEP}Q)"), meaning_width)]
        out.append(line((text, name, rng, wrapped[0])))
        out.extend(line(("", "", "", more)) for more in wrapped[1:])
    return "\n".join(out)


def action_to_sigma(a: np.ndarray, sigma_ref: np.ndarray, sigma_max: float) -> np.ndarray:
    """Defender action in [-1, 1] -> sigma in [0, sigma_max], piecewise linear through the
    reference: a = -1 -> 0, a = 0 -> sigma_ref (exactly), a = 1 -> sigma_max."""
    a = np.asarray(a, dtype=float)
    return np.where(a <= 0.0, sigma_ref * (1.0 + a), sigma_ref + a * (sigma_max - sigma_ref))


def sigma_to_action(sigma: np.ndarray, sigma_ref: np.ndarray, sigma_max: float) -> np.ndarray:
    """Inverse of :func:`action_to_sigma` (sigma clipped to [0, sigma_max] first)."""
    s = np.clip(np.asarray(sigma, dtype=float), 0.0, sigma_max)
    ref = np.asarray(sigma_ref, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        low = np.where(ref > 0, s / np.where(ref > 0, ref, 1.0) - 1.0, 0.0)
        span = sigma_max - ref
        high = np.where(span > 0, (s - ref) / np.where(span > 0, span, 1.0), 0.0)
    return np.clip(np.where(s <= ref, low, high), -1.0, 1.0)


def action_dims(n_slots: int, n_dg: int, sigma_per_node: bool) -> dict[str, int]:
    """The action sizes: the attacker's 2 S (P, Q per slot), the defender's 3 or 3 N."""
    return {"attacker": 2 * n_slots, "defender": 3 * n_dg if sigma_per_node else 3}


__all__ = [
    "DEFENDER_TERMS",
    "INJECTION_FORMS",
    "LINK",
    "LINK_FIELDS",
    "OBSERVATIONS",
    "OBS_CLIP",
    "PHI_CAP",
    "ROLES",
    "TABLE_WIDTH",
    "TERM_CLIP",
    "TERM_NAMES",
    "TIME",
    "Field",
    "Group",
    "GroupSpec",
    "Layout",
    "action_dims",
    "action_to_sigma",
    "build_layout",
    "groups_of",
    "markdown_table",
    "sigma_to_action",
    "spec_table",
]
