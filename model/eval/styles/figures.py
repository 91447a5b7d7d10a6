"""Figures of the styles evaluation: confusion matrices (PNG) and GIFs of skeletons walking side by
side, drawn from ``model.eval.animate``'s oblique camera (matplotlib's Agg backend)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

GIF_LIMIT_BYTES = 3_000_000


def plot_confusion(cm: np.ndarray, names, path: Path, title: str) -> None:
    """A confusion matrix (rows: true/requested style, columns: predicted), counts written in the
    cells, colour = the row's fraction."""
    from model.eval.report import _pyplot

    plt = _pyplot()
    k = len(names)
    frac = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * k, 1.0 + 0.7 * k), dpi=100)
    ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    for i in range(k):
        for j in range(k):
            ax.text(j, i, str(int(cm[i, j])), ha="center", va="center", fontsize=8,
                    color="white" if frac[i, j] > 0.6 else "black")
    ax.set_xticks(range(k), names, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(k), [f"{n} ({int(s)})" for n, s in zip(names, cm.sum(1))], fontsize=8)
    ax.set_xlabel("predicted style")
    ax.set_ylabel("style (windows)")
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


_YAW, _PITCH = np.radians(35.0), np.radians(20.0)  # the camera of model.eval.animate


def _project(p: np.ndarray, centre: np.ndarray):
    q = p - centre
    x = q[..., 0] * np.cos(_YAW) - q[..., 2] * np.sin(_YAW)
    zc = q[..., 0] * np.sin(_YAW) + q[..., 2] * np.cos(_YAW)
    return x, q[..., 1] * np.cos(_PITCH) - zc * np.sin(_PITCH)


class _Panel:
    """One panel of a GIF: the ground grid (1 m squares), the root's path so far and the skeleton,
    from ``model.eval.animate``'s oblique camera following the root. The artists are made once and
    moved every frame (much faster than redrawing the axes)."""

    def __init__(self, ax, skeleton, title: str, grid: int = 2) -> None:
        ax.set_axis_off()
        ax.set_xlim(-1.1, 1.1)
        ax.set_ylim(-0.55, 1.95)
        ax.set_aspect("equal")
        self.grid_n = grid
        self.grid = [ax.plot([], [], color="0.85", lw=0.5)[0] for _ in range(2 * (2 * grid + 1))]
        self.path = ax.plot([], [], color="tab:orange", lw=0.8)[0]
        self.bones = skeleton.bones()
        self.lines = []
        for _, child in self.bones:
            name = skeleton.joints[child].lower()
            colour = "tab:blue" if "left" in name else "tab:red" if "right" in name else "0.3"
            self.lines.append(ax.plot([], [], color=colour, lw=1.8, solid_capstyle="round")[0])
        ax.text(0.5, 0.97, title, transform=ax.transAxes, fontsize=7, ha="center", va="top")
        self.note = ax.text(0.5, 0.02, "", transform=ax.transAxes, fontsize=5.5, ha="center", va="bottom", color="0.3")

    def update(self, world: np.ndarray, f: int, note: str = "") -> None:
        root = world[:, 0]
        centre = np.array([root[f, 0], 0.0, root[f, 2]])
        k = self.grid_n
        g = np.arange(np.floor(centre[0]) - k, np.floor(centre[0]) + k + 1)
        h = np.arange(np.floor(centre[2]) - k, np.floor(centre[2]) + k + 1)
        lines = [np.stack([np.full_like(h, gx), np.zeros_like(h), h], -1) for gx in g]
        lines += [np.stack([g, np.zeros_like(g), np.full_like(g, gz)], -1) for gz in h]
        for artist, pts in zip(self.grid, lines):
            artist.set_data(*_project(pts, centre))
        self.path.set_data(*_project(np.stack([root[:f + 1, 0], np.zeros(f + 1), root[:f + 1, 2]], -1), centre))
        x, y = _project(world[f], centre)
        for artist, (parent, child) in zip(self.lines, self.bones):
            artist.set_data(x[[parent, child]], y[[parent, child]])
        self.note.set_text(note)


def render_gif(worlds: list, titles: list, skeleton, fps: float, path: Path, notes=None, caption: str = "",
               step: int = 2, panel_in: float = 1.35, dpi: int = 64, limit: int = GIF_LIMIT_BYTES) -> dict:
    """A GIF of ``len(worlds)`` panels in one row, each ``(F, J, 3)`` world positions (root = joint 0),
    every ``step``-th frame (``fps / step`` GIF frames per second). ``notes[p][f]``: a line under
    panel p at frame f. Re-rendered coarser (every other frame again, smaller) until it is under
    ``limit`` bytes. Returns the GIF's frames, size and frame step."""
    from model.eval.report import _pyplot

    plt = _pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    n = len(worlds)
    F = min(len(w) for w in worlds)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = textwrap.wrap(caption, max(20, int(panel_in * n * 19))) if caption else []
    top = 0.11 * len(lines) + (0.04 if lines else 0.0)  # inches of caption above the panels
    height = panel_in * 1.14 + top
    for _ in range(4):
        fig, axes = plt.subplots(1, n, figsize=(panel_in * n, height), dpi=dpi, squeeze=False)
        fig.subplots_adjust(0, 0, 1, 1 - top / height, 0, 0)
        if lines:
            fig.suptitle("\n".join(lines), fontsize=6.5, y=0.995, va="top")
        panels = [_Panel(ax, skeleton, titles[p]) for p, ax in enumerate(axes[0])]
        frames = list(range(0, F, step))

        def draw(f, panels=panels):
            for p, panel in enumerate(panels):
                panel.update(worlds[p], f, notes[p][f] if notes else "")
            return []

        anim = FuncAnimation(fig, draw, frames=frames, interval=1000.0 * step / fps)
        anim.save(path, writer=PillowWriter(fps=fps / step))
        plt.close(fig)
        size, used = path.stat().st_size, step
        if size <= limit:
            break
        step, dpi = step * 2, max(40, int(dpi * 0.8))
    return {"file": path.name, "bytes": int(size), "frames": len(frames), "frame_step": used,
            "gif_fps": fps / used, "panels": n}
