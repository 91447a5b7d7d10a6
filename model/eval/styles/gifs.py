"""The GIFs of the styles evaluation: the recorded walks of each style, every style generated under
the same controls, and style changes mid-walk."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from model.eval.styles.figures import render_gif
from model.eval.styles.gait import world_of
from model.eval.styles.generation import VARIANT_LABELS, generate_rows, row_seed, sampler_label
from model.eval.styles.rollout import command_rows
from model.eval.styles.takes import Takes

log = logging.getLogger(__name__)

DEFAULT_CHANGES = ("normal:exhausted:80", "elderly:active:80")  # FROM:TO:FRAME of the change GIF


def style_gifs(bundle, test: Takes, names, speeds: dict, sampler, k_step, opts, out: Path) -> dict:
    """report.json's ``gifs`` section, writing into ``out``: ``styles_recorded.gif`` (the recorded
    test walks of each style), ``styles_walk.gif`` (every style under the same history and
    controls) and ``style_change.gif`` (the changes of ``opts.changes``), the variant the service
    serves. ``speeds``: ``rollout.style_speeds`` (its ``"all"`` entry sets the commands' speeds)."""
    from model.runtime.commands import Command
    from model.runtime.style import StyleTrack

    m = bundle.manifest
    T_h, sk, fps = m.history_frames, m.skeleton, m.fps
    lock = m.foot_lock is not None  # what the service serves
    variant = "lock" if lock else "network"
    walk = np.flatnonzero(test.walking & (test.style == m.style.default) & (test.content == "walk"))
    if not len(walk):
        walk = np.flatnonzero(test.walking) if test.walking.any() else np.arange(len(test))
    i = int(walk[0])
    p, c = test.poses[i], test.controls[i]
    F = opts.gif_frames
    a = F * 3 // 8
    cmds = [Command("walk", a), Command("turn-left", F // 4), Command("walk", F - a - F // 4)]
    u = command_rows(m, p[:T_h], c[:T_h], cmds, speeds["all"])
    seed = row_seed(opts.seed0, 0, test.clip[i])
    # the recorded test walks of every style, for reference
    worlds, titles, clips = [], [], []
    for n in names:
        own = np.flatnonzero(test.walking & (test.style == n) & (test.content == "walk"))
        own = own if len(own) else np.flatnonzero(test.walking & (test.style == n))
        if len(own):
            k = int(own[0])
            worlds.append(world_of(test.poses[k], test.controls[k])[:F])
            titles.append(n)
            clips.append(int(test.clip[k]))
    out_gifs = {}
    if worlds:
        out_gifs["recorded"] = render_gif(worlds, titles, sk, fps, out / "styles_recorded.gif",
                                          caption="recorded test walks of each style (not generated)",
                                          step=opts.gif_step, dpi=80)
        out_gifs["recorded"]["what"] = f"recorded test takes (first clips {clips}), for reference"
    what = f"{VARIANT_LABELS[variant]}, {sampler_label(m, sampler, k_step)}, seed {seed}"
    g = generate_rows(bundle, [p[:T_h]] * len(names), [c[:T_h]] * len(names), [u] * len(names), [seed] * len(names),
                      list(names), sampler=sampler, frames_per_step=k_step, lock=lock)
    worlds = [world_of(q, cc)[T_h:] for q, cc in zip(g.poses[variant], g.controls)]
    out_gifs["styles"] = render_gif(worlds, list(names), sk, fps, out / "styles_walk.gif",
                                    caption=f"same history (clip {test.clip[i]}) and controls "
                                            f"{', '.join(f'{x.name} {x.frames}' for x in cmds)} frames; {what}",
                                    step=opts.gif_step, dpi=80)
    out_gifs["styles"]["what"] = what
    # style changes
    changes, titles, notes = [], [], []
    for spec in opts.changes:
        a_, b_, f_ = spec.split(":")
        if a_ not in names or b_ not in names:
            log.warning("style change %s: not this bundle's styles; skipped", spec)
            continue
        changes.append((a_, b_, int(f_)))
    if changes:
        Fc = max(opts.gif_frames, max(f for *_, f in changes) + 2 * m.style.ramp_frames + 20)
        cmds = [Command("walk", Fc)]
        u = command_rows(m, p[:T_h], c[:T_h], cmds, speeds["all"])
        g = generate_rows(bundle, [p[:T_h]] * len(changes), [c[:T_h]] * len(changes), [u] * len(changes),
                          [seed] * len(changes), [x[0] for x in changes], [[(x[2], x[1])] for x in changes],
                          sampler=sampler, frames_per_step=k_step, lock=lock)
        worlds = [world_of(q, cc)[T_h:] for q, cc in zip(g.poses[variant], g.controls)]
        for a_, b_, f_ in changes:
            track = StyleTrack(m.style, a_)
            track.set_style(b_, f_)
            w = track.weights(np.arange(Fc))
            ia, ib = names.index(a_), names.index(b_)
            titles.append(f"{a_} -> {b_} at frame {f_}")
            notes.append([f"f {t}: {a_} {w[t, ia]:.0%} / {b_} {w[t, ib]:.0%}" for t in range(Fc)])
        out_gifs["change"] = render_gif(worlds, titles, sk, fps, out / "style_change.gif", notes=notes,
                                        caption=f"walk; change ramps over {m.style.ramp_frames} frames; {what}",
                                        step=opts.gif_step, panel_in=2.2, dpi=72)
        out_gifs["change"]["what"] = what
        out_gifs["change"]["changes"] = [list(x) for x in changes]
    return out_gifs
