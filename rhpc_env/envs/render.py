"""Rendering of an episode so far as a matplotlib figure (``render_mode`` "rgb_array" / "human").

Owns the figure of the front ends' ``render()``: what is drawn and how a frame is updated.

Four panels over time t (s): the standardized increments x_i (P solid, Q dashed), the DG outputs
(P in MW solid, Q in MVAr dashed), the attention weight of every link (compromised links in
red, thicker) and an alarm raster (one row per link, a mark at every step with an alarm of any
detector; compromised links' labels in red). The vertical dotted line marks ``fdi.start_s``.

"rgb_array" draws on an Agg canvas (no window, no pyplot state) and returns an (H, W, 3) uint8
array (H, W fixed by ``FIGSIZE`` and ``DPI``: 720 x 640); "human" draws the same figure in a
pyplot window and refreshes it (``plt.pause``) at reset, every ``human_every`` steps (default
10) and at every explicit ``render()``. The recorder keeps one entry per step of env ``row`` (0)
of the core; it only records when the env has a render mode, so rendering costs nothing
otherwise.

Speed. The figure, its axes, lines, legend, labels and layout are made once per renderer
(:class:`EpisodeFigure`); a frame only sets the artists' data and limits and draws the canvas,
which keeps a frame of a full 1000-step episode above the envs' ``render_fps`` (10). A full
redraw (:func:`draw_episode` on a cleared figure, the former renderer) spends most of its time
re-creating the axes and in ``tight_layout``. ``python -m rhpc_env.lab.bench render``
(:func:`rhpc_env.lab.bench.bench_render`) times both on the same episode. matplotlib is
imported only inside the functions that draw, so importing this module costs nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

FIGSIZE = (8.0, 9.0)
DPI = 80
ALARM_MARK = {"s": 6, "marker": "|", "color": "black"}


def _arrays(history: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The history's entries stacked over time (non-finite x as NaN, so lines break there)."""
    x = np.stack([h["x"] for h in history])  # (T, N, 2)
    return {
        "t": np.array([h["t"] for h in history]),
        "x": np.where(np.isfinite(x), x, np.nan),
        "p": np.stack([h["p_dg_mw"] for h in history]),
        "q": np.stack([h["q_dg_mvar"] for h in history]),
        "w": np.stack([h["weights"] for h in history]),  # (T, E)
        "alarms": np.stack([h["alarms"] for h in history]),  # (T, E)
        "comp": np.asarray(history[-1]["compromised"], dtype=bool),
    }


class EpisodeFigure:
    """The four panels of an episode, built once into ``fig``; :meth:`update` sets their data.

    Everything that does not change from frame to frame (axes, titles, legend, tick labels, the
    ``fdi.start_s`` marker, the layout, the title and axis-label positions) is made here; a
    frame only sets the lines' data, the alarm marks and the compromised-link colours. The
    time axis spans the whole episode (``t_end``, extended if the history runs past it) and the
    y range of the first two panels only grows within an episode (with 10 % headroom, reset by
    :meth:`new_episode`), so most frames change no limit: with ``blit`` (the Agg canvas) such a
    frame restores the saved background (axes, ticks, labels) and draws only the data artists.
    """

    def __init__(self, fig: Any, dg_names: list[str], link_labels: list[str],
                 start_s: float, t_end: float | None = None, blit: bool = False) -> None:
        self.fig = fig
        self.blit = bool(blit)
        self.axes = axes = fig.subplots(4, 1, sharex=True)
        colors = [f"C{i}" for i in range(len(dg_names))]
        n_links = len(link_labels)

        ax = axes[0]
        self.x_lines = [(ax.plot([], [], color=c, label=name)[0],
                         ax.plot([], [], color=c, ls="--")[0])
                        for c, name in zip(colors, dg_names, strict=True)]
        ax.set_ylabel("x (P -, Q --)")
        self.legend = ax.legend(loc="upper left", ncol=max(1, len(dg_names)), fontsize=7)
        ax.set_title("standardized increments", y=1.0)

        ax = axes[1]
        self.out_lines = [(ax.plot([], [], color=c)[0], ax.plot([], [], color=c, ls="--")[0])
                          for c in colors]
        ax.set_ylabel("MW / MVAr")
        ax.set_title("DG outputs (P -, Q --)", y=1.0)

        ax = axes[2]
        self.w_lines = [ax.plot([], [], color="0.5", lw=0.7)[0] for _ in range(n_links)]
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("a_ij")
        ax.set_title("attention weights (compromised links red)", y=1.0)

        ax = axes[3]
        self.alarm_marks = ax.scatter(np.zeros(0), np.zeros(0), **ALARM_MARK)
        ax.set_yticks(range(n_links))
        ax.set_yticklabels(link_labels, fontsize=5)
        ax.set_ylim(-0.5, n_links - 0.5)
        ax.set_xlabel("t (s)")
        ax.set_title("alarms (any detector)", y=1.0)
        for a in axes:
            a.axvline(start_s, color="0.3", ls=":", lw=0.8)
        self._start_s = float(start_s)
        self._t_end = max(float(t_end or 0.0), self._start_s)
        self._xlim = (0.0, self._t_end if self._t_end > 0 else 1.0)
        axes[3].set_xlim(*self._xlim)
        self._ylim: list[tuple[float, float] | None] = [None, None]
        self._comp: np.ndarray | None = None
        # The data artists, in drawing order (the legend last: it stays above the lines).
        self.dynamic = [*(ln for pair in self.x_lines for ln in pair),
                        *(ln for pair in self.out_lines for ln in pair),
                        *self.w_lines, self.alarm_marks, self.legend]
        if self.blit:
            for artist in self.dynamic:
                artist.set_animated(True)
        self._background = None
        fig.tight_layout()  # once: the layout is the same for every frame of the renderer
        # Pin the titles (y=1.0 above) and the axis labels where the layout put them:
        # matplotlib would otherwise re-measure every tick label of the shared axes on each
        # frame to place them (a third of a frame's time).
        fig.canvas.draw()
        for a in axes:
            for axis in (a.xaxis, a.yaxis):
                label = axis.label
                if label.get_text():
                    xy = label.get_transform().transform(label.get_position())
                    axis.set_label_coords(*a.transAxes.inverted().transform(xy))
        self._background = None

    def new_episode(self) -> None:
        """Forget the y ranges of the last episode (they only grow within one)."""
        self._ylim = [None, None]

    def _grow_ylim(self, i: int, values: np.ndarray) -> None:
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            return
        lo, hi = float(finite.min()), float(finite.max())
        old = self._ylim[i]
        if old is not None and old[0] <= lo and hi <= old[1]:
            return
        if old is not None:
            lo, hi = min(lo, old[0]), max(hi, old[1])
        span = hi - lo if hi > lo else max(abs(hi), 1e-3)
        self._ylim[i] = (lo - 0.1 * span, hi + 0.1 * span)
        self.axes[i].set_ylim(*self._ylim[i])
        self._background = None

    def update(self, history: list[dict[str, Any]]) -> None:
        """Set every artist to ``history`` (entries of ``RHPCCore.render_row``)."""
        if not history:
            return
        d = _arrays(history)
        t = d["t"]
        for i, (lp, lq) in enumerate(self.x_lines):
            lp.set_data(t, d["x"][:, i, 0])
            lq.set_data(t, d["x"][:, i, 1])
        for i, (lp, lq) in enumerate(self.out_lines):
            lp.set_data(t, d["p"][:, i])
            lq.set_data(t, d["q"][:, i])
        for e, line in enumerate(self.w_lines):
            line.set_data(t, d["w"][:, e])
        kk, ee = np.nonzero(d["alarms"])
        self.alarm_marks.set_offsets(np.column_stack([t[kk], ee]) if kk.size else
                                     np.zeros((0, 2)))
        comp = d["comp"]
        if self._comp is None or not np.array_equal(comp, self._comp):
            self._comp = comp.copy()
            labels = self.axes[3].get_yticklabels()
            for e, line in enumerate(self.w_lines):
                line.set_color("red" if comp[e] else "0.5")
                line.set_linewidth(1.8 if comp[e] else 0.7)
                if e < len(labels):
                    labels[e].set_color("red" if comp[e] else "black")
            self._background = None
        self._grow_ylim(0, d["x"])
        self._grow_ylim(1, np.concatenate([d["p"].ravel(), d["q"].ravel()]))
        xlim = (min(0.0, float(t[0])), max(self._xlim[1], float(t[-1])))
        if xlim != self._xlim:  # past the episode's end (a Gym view stepped past its horizon)
            self._xlim = xlim
            self.axes[3].set_xlim(*xlim)
            self._background = None

    def draw(self, canvas: Any) -> None:
        """Draw the figure on ``canvas`` (Agg): the saved background and the data artists when
        ``blit`` and no limit changed since the last frame, else everything."""
        if not self.blit:
            canvas.draw()
            return
        if self._background is None:
            canvas.draw()  # everything but the animated data artists
            self._background = canvas.copy_from_bbox(self.fig.bbox)
        else:
            canvas.restore_region(self._background)
        for artist in self.dynamic:
            artist.axes.draw_artist(artist)


class EpisodeRenderer:
    """Records the episode of one env of a :class:`rhpc_env.envs.core.RHPCCore` and draws it.

    The figure and its artists are made at the first ``render()`` and reused for every later
    frame (of every episode) until ``close()``.
    """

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
        self._plot: EpisodeFigure | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fig": None, "_canvas": None, "_plot": None}

    def reset(self) -> None:
        self.history = [self.core.render_row(self.row)]
        if self._plot is not None:
            self._plot.new_episode()
        if self.render_mode == "human":
            self.render()

    def record(self) -> None:
        self.history.append(self.core.render_row(self.row))
        if self.render_mode == "human" and (len(self.history) - 1) % self.human_every == 0:
            self.render()

    def _figure(self) -> EpisodeFigure:
        if self._plot is None:
            if self.render_mode == "human":
                import matplotlib.pyplot as plt

                self._fig = plt.figure(figsize=FIGSIZE, dpi=DPI)
            else:
                from matplotlib.backends.backend_agg import FigureCanvasAgg
                from matplotlib.figure import Figure

                self._fig = Figure(figsize=FIGSIZE, dpi=DPI)
                self._canvas = FigureCanvasAgg(self._fig)
            self._plot = EpisodeFigure(self._fig, list(self.core.names),
                                       self.core.link_labels(), self.core.start_s,
                                       self.core.T * self.core.dt,
                                       blit=self.render_mode == "rgb_array")
        return self._plot

    def render(self) -> np.ndarray | None:
        plot = self._figure()
        plot.update(self.history)
        if self.render_mode == "rgb_array":
            plot.draw(self._canvas)
            return np.asarray(self._canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt

        self._fig.canvas.draw_idle()
        plt.pause(0.001)
        return None

    def close(self) -> None:
        if self._fig is not None and self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None
        self._canvas = None
        self._plot = None


def draw_episode(
    fig: Any,
    history: list[dict[str, Any]],
    dg_names: list[str],
    link_labels: list[str],
    start_s: float,
) -> None:
    """Draw the four panels of ``history`` (entries of ``RHPCCore.render_row``) into ``fig``
    from scratch (new axes and artists, ``tight_layout``): a one-off figure, e.g. to save. The
    renderer keeps one :class:`EpisodeFigure` instead, much faster per frame."""
    axes = fig.subplots(4, 1, sharex=True)
    if not history:
        return
    d = _arrays(history)
    t, x, p, q, w, comp = d["t"], d["x"], d["p"], d["q"], d["w"], d["comp"]
    colors = [f"C{i}" for i in range(len(dg_names))]

    ax = axes[0]
    for i, name in enumerate(dg_names):
        ax.plot(t, x[:, i, 0], color=colors[i], label=name)
        ax.plot(t, x[:, i, 1], color=colors[i], ls="--")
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
    kk, ee = np.nonzero(d["alarms"])
    ax.scatter(t[kk], ee, **ALARM_MARK)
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


__all__ = ["ALARM_MARK", "DPI", "FIGSIZE", "EpisodeFigure", "EpisodeRenderer", "draw_episode"]
