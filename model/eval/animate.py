"""``python -m model.eval.animate``: an animated GIF of a bundle walking under named controls.

The bundle generates one request through the torch-free runtime (``synthesis.generate``) from a
recorded history, under a sequence of named controls (``walk``, ``turn-left``, ... as
``modiff generate --controls``); the GIF draws the world-space skeleton from an oblique camera that
follows the root, the ground grid and the root's path so far, one GIF frame per generated frame
(at the bundle's frame rate), with the current command written in the corner.

    python -m model.eval.animate --bundle modiff/bundles/default --out docs/default-walk.gif \
        --controls walk:60,turn-left:70,walk:30,turn-right:70,walk:40
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _segments(spec: str) -> list[tuple[str, int]]:
    out = []
    for seg in spec.split(","):
        name, _, n = seg.strip().partition(":")
        out.append((name, int(n)))
    return out


def render(bundle_dir: str, data: str, clip: int, controls: str, seed: int, out: str, size: float = 3.4) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    from model.data.dataset import load_prepared
    from model.runtime.bundle import load_bundle
    from model.runtime.cli import named_controls
    from model.runtime.synthesis import generate
    from model.runtime.trajectory import to_world

    b = load_bundle(bundle_dir)
    m = b.manifest
    P, T_h, sk = m.pose_dim, m.history_frames, m.skeleton
    segs = _segments(controls)
    frames = sum(n for _, n in segs)
    c = load_prepared(data).clips[clip]
    ctl = named_controls(controls, frames, m, start=c[T_h - 1, P:])  # ramped from the history's last control
    labels = [name for name, n in segs for _ in range(n)]
    res = generate(b, c[:T_h, :P], c[:T_h, P:], ctl, seed=seed)
    world = to_world(res.frames, res.trajectory).reshape(frames, -1, 3)  # (F, J, 3) metres, y up
    root = world[:, 0]

    fig = plt.figure(figsize=(size, size * 0.75), dpi=80)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_axis_off()
    yaw, pitch = np.radians(35.0), np.radians(20.0)

    def project(p, centre):
        q = p - centre  # (..., 3)
        x = q[..., 0] * np.cos(yaw) - q[..., 2] * np.sin(yaw)
        zc = q[..., 0] * np.sin(yaw) + q[..., 2] * np.cos(yaw)
        y = q[..., 1] * np.cos(pitch) - zc * np.sin(pitch)
        return x, y

    side = {j: ("tab:blue" if "left" in n else "tab:red" if "right" in n else "0.3") for j, n in enumerate(sk.joints)}

    def draw(f):
        ax.clear()
        ax.set_axis_off()
        centre = np.array([root[f, 0], 0.0, root[f, 2]])
        g = np.arange(np.floor(centre[0]) - 3, np.floor(centre[0]) + 4)
        h = np.arange(np.floor(centre[2]) - 3, np.floor(centre[2]) + 4)
        for gx in g:  # ground grid, 1 m squares
            x, y = project(np.stack([np.full_like(h, gx), np.zeros_like(h), h], -1), centre)
            ax.plot(x, y, color="0.85", lw=0.6)
        for gz in h:
            x, y = project(np.stack([g, np.zeros_like(g), np.full_like(g, gz)], -1), centre)
            ax.plot(x, y, color="0.85", lw=0.6)
        path = np.stack([root[: f + 1, 0], np.zeros(f + 1), root[: f + 1, 2]], -1)
        x, y = project(path, centre)
        ax.plot(x, y, color="tab:orange", lw=1.0)
        x, y = project(world[f], centre)
        for parent, child in sk.bones():
            ax.plot(x[[parent, child]], y[[parent, child]], color=side[child], lw=2.2, solid_capstyle="round")
        ax.set_xlim(-1.6, 1.6)
        ax.set_ylim(-0.9, 1.5)
        ax.set_aspect("equal")
        ax.text(0.03, 0.95, f"{labels[f]}   t = {f / m.fps:4.1f} s", transform=ax.transAxes, fontsize=8, va="top")
        ax.text(0.03, 0.03, f"{m.model.get('name')} · {m.default_sampler.name}-{m.default_sampler.steps}",
                transform=ax.transAxes, fontsize=6, color="0.4")

    anim = FuncAnimation(fig, draw, frames=frames, interval=1000.0 / m.fps)
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(out_path, writer=PillowWriter(fps=m.fps))
    plt.close(fig)
    log.info("%d frames -> %s (%.0f kB)", frames, out_path, out_path.stat().st_size / 1e3)
    return out_path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="modiff/bundles/default")
    ap.add_argument("--data", default="data/prepared/humanoid3d.npz", help="clip file for the history")
    ap.add_argument("--clip", type=int, default=0, help="clip whose first T_h frames are the history")
    ap.add_argument("--controls", default="walk:60,turn-left:70,walk:30,turn-right:70,walk:40")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/default-walk.gif")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    render(args.bundle, args.data, args.clip, args.controls, args.seed, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
