"""Rendering of an episode so far as a matplotlib figure (``render_mode`` "rgb_array" / "human").

Four panels over time t (s): the standardized increments x_i (P solid, Q dashed), the DG outputs
(P in MW solid, Q in MVAr dashed), the attention weight of every link (compromised links in
red, thicker) and an alarm raster (one row per link, a mark at every step with an alarm of any
detector; compromised links' labels in red). The vertical dotted line marks ``fdi.start_s``.

"rgb_array" draws on an Agg canvas (no window, no pyplot state) and returns an (H, W, 3) uint8
array; "human" draws the same figure in a pyplot window and refreshes it (``plt.pause``) at
reset, every ``human_every`` steps (default 10: a redraw costs ~0.1-0.3 s) and at every explicit
``render()``. The recorder keeps one entry per step of env ``row`` (0) of the core; it only
records when the env has a render mode, so rendering costs nothing otherwise.
"""

from __future__ import annotations

from typing import Any

import numpy as np

FIGSIZE = (8.0, 9.0)
DPI = 80


class EpisodeRenderer:
    """Records the episode of one env of a :class:`rhpc_env.envs.core.RHPCCore` and draws it."""

    def __init__(self, core: Any, render_mode: str, row: int = 0, human_every: int = 10) -> None:
        if render_mode not in ("rgb_array", "human"):
            raise ValueError(f"render_mode must be 'rgb_array' or 'human', got {render_mode!r}")
        self.core = core
        self.render_mode = render_mode
        self.row = row
        self.human_every = max(1, int(human_every))
        self.history: list[dict[str, Any]] = []
        self._fig = None
        self._canvas = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fig": None, "_canvas": None}

    def reset(self) -> None:
        self.history = [self.core.render_row(self.row)]
        if self.render_mode == "human":
            self.render()

    def record(self) -> None:
        self.history.append(self.core.render_row(self.row))
        if self.render_mode == "human" and (len(self.history) - 1) % self.human_every == 0:
            self.render()

    def _figure(self):
        if self._fig is None:
            if self.render_mode == "human":
                import matplotlib.pyplot as plt

                self._fig = plt.figure(figsize=FIGSIZE, dpi=DPI)
            else:
                from matplotlib.backends.backend_agg import FigureCanvasAgg
                from matplotlib.figure import Figure

                self._fig = Figure(figsize=FIGSIZE, dpi=DPI)
                self._canvas = FigureCanvasAgg(self._fig)
        return self._fig

    def render(self) -> np.ndarray | None:
        fig = self._figure()
        fig.clear()
        draw_episode(fig, self.history, list(self.core.names), self.core.link_labels(),
                     self.core.start_s)
        if self.render_mode == "rgb_array":
            self._canvas.draw()
            return np.asarray(self._canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt

        fig.canvas.draw_idle()
        plt.pause(0.001)
        return None

    def close(self) -> None:
        if self._fig is not None and self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None
        self._canvas = None


def draw_episode(
    fig: Any,
    history: list[dict[str, Any]],
    dg_names: list[str],
    link_labels: list[str],
    start_s: float,
) -> None:
    """Draw the four panels of ``history`` (entries of ``RHPCCore.render_row``) into ``fig``."""
    axes = fig.subplots(4, 1, sharex=True)
    if not history:
        return
    t = np.array([h["t"] for h in history])
    x = np.stack([h["x"] for h in history])  # (T, N, 2)
    p = np.stack([h["p_dg_mw"] for h in history])
    q = np.stack([h["q_dg_mvar"] for h in history])
    w = np.stack([h["weights"] for h in history])  # (T, E)
    alarms = np.stack([h["alarms"] for h in history])  # (T, E)
    comp = history[-1]["compromised"]
    colors = [f"C{i}" for i in range(len(dg_names))]
    finite = np.isfinite

    ax = axes[0]
    for i, name in enumerate(dg_names):
        ax.plot(t, np.where(finite(x[:, i, 0]), x[:, i, 0], np.nan), color=colors[i], label=name)
        ax.plot(t, np.where(finite(x[:, i, 1]), x[:, i, 1], np.nan), color=colors[i], ls="--")
    ax.set_ylabel("x (P -, Q --)")
    ax.legend(loc="upper left", ncol=len(dg_names), fontsize=7)
    ax.set_title("standardized increments")

    ax = axes[1]
    for i in range(len(dg_names)):
        ax.plot(t, p[:, i], color=colors[i])
        ax.plot(t, q[:, i], color=colors[i], ls="--")
    ax.set_ylabel("MW / MVAr")
    ax.set_title("DG outputs (P -, Q --)")

    ax = axes[2]
    for e in range(w.shape[1]):
        if comp[e]:
            ax.plot(t, w[:, e], color="red", lw=1.8)
        else:
            ax.plot(t, w[:, e], color="0.5", lw=0.7)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("a_ij")
    ax.set_title("attention weights (compromised links red)")

    ax = axes[3]
    kk, ee = np.nonzero(alarms)
    ax.scatter(t[kk], ee, s=6, marker="|", color="black")
    ax.set_yticks(range(len(link_labels)))
    ax.set_yticklabels(link_labels, fontsize=5)
    for label, c in zip(ax.get_yticklabels(), comp, strict=True):
        if c:
            label.set_color("red")
    ax.set_ylim(-0.5, len(link_labels) - 0.5)
    ax.set_xlabel("t (s)")
    ax.set_title("alarms (any detector)")
    for ax in axes:
        ax.axvline(start_s, color="0.3", ls=":", lw=0.8)
    fig.tight_layout()


__all__ = ["EpisodeRenderer", "draw_episode"]
