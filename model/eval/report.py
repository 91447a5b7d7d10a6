"""Report files of an evaluation: report.md (the paper's table layout), report.json and figures.

Tables follow the paper: the recorded data first, then one row per model, and in every column
the model value closest to the recorded data's in bold (for the RMSE columns, whose recorded value
is 0 or undefined, the smallest). Values are means over seeds, with the standard deviation over
seeds after "±" when there are several seeds. Figures use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from model.eval import metrics as M
from model.skeleton import Skeleton

log = logging.getLogger(__name__)

# column key -> (header, decimals, target rule): "recorded" = closest to the recorded row's value,
# "zero" = closest to 0 (the recorded data's error is 0 or undefined), None = never bold.
COLUMNS = {
    "f_est": ("f_est", 0, "recorded"),
    "v_tol95": ("v_tol^95 (cm/s)", 0, "recorded"),
    "mu": ("μ (s)", 3, "recorded"),
    "sigma": ("σ (s)", 3, "recorded"),
    "rmse": ("RMSE (cm)", 3, "zero"),
    "rmse_ge": ("RMSE_ge (cm)", 3, "zero"),
    "rmse_re": ("RMSE_re (cm)", 3, "zero"),
    "f_max": ("f_max", 0, "recorded"),
    "skate": ("skate (cm/s)", 2, "recorded"),
    "diversity": ("diversity (cm)", 2, None),
    "pos_rmse_re": ("position RMSE_re (cm)", 2, "zero"),
    "f_est_rel": ("f_est / recorded f_max", 2, "recorded"),
    "bones_off_15": ("frames with a bone >15% off", 3, "zero"),
    "bone_worst": ("worst bone error (fraction of length)", 2, "zero"),
    "skate_camdm": ("CAMDM skate (toe / root displacement)", 3, "recorded"),
    "skate_gmd": ("GMD skating ratio", 3, "recorded"),
    "skate_dart": ("DART skate (m/s)", 3, "recorded"),
    "jerk": ("DART jerk (m/s³)", 0, "recorded"),
}
TABLE_I = ("f_est", "v_tol95", "mu", "sigma", "rmse")
TABLE_II = ("f_est", "v_tol95", "mu", "sigma", "rmse_ge", "rmse_re")
EXTRA_I = ("f_max", "f_est_rel", "skate", "diversity")
EXTRA_II = ("f_max", "f_est_rel", "skate", "diversity", "pos_rmse_re")
FRAMES = ("bones_off_15", "bone_worst")
SKATING = ("skate", "skate_camdm", "skate_gmd", "skate_dart", "jerk")
SUMMARY = ("f_est", "f_est_rel", "v_tol95", "rmse", "bones_off_15", "bone_worst", "skate", "skate_camdm",
           "skate_gmd", "skate_dart")
TITLES = {"complete": "Table I: complete input",
          "incomplete": "Table II: incomplete input (right arm of the past frames missing)"}
NOT_PEAKED = "†"  # marks f_est / v_tol^95 of a row whose footstep curve has not peaked in the sweep
# Table II's columns name what the missing arm was: the generation context (RMSE_ge and the
# footstep columns) and what the reconstruction was fed (RMSE_re), which differ for the "reconstructed"
# context and, in reports written before both were measured, for "zero" (whose RMSE_re was mean-fed).
CONTEXT_NAMES = {"zero": "raw zeros", "mean": "mean pose", "reconstructed": "reconstructed first"}
FEED_NAMES = {"zero": "fed raw zeros", "mean": "fed the mean pose"}
PAPER_STEPS = 100  # the paper's S: its Algorithm 2 (our "paper" setting) runs DDPM over all S steps
PUBLISHED_MOGLOW_HIDDEN = 512  # the published locomotion MoGlow's coupling LSTM width


def conditions(entry: dict) -> list[str]:
    """The condition keys of one setting's entry: "complete", "incomplete", "incomplete_<context>"."""
    keys = [k for k in ("complete", "incomplete") if k in entry]
    return keys + sorted(k for k in entry if k.startswith("incomplete_"))


def condition_title(entry: dict, key: str) -> str:
    if key == "complete":
        return TITLES["complete"]
    what = entry[key].get("description")
    head = TITLES["incomplete"] if key == "incomplete" else "Table II variant: incomplete input"
    head = f"{head}; {what}" if what else head
    return f"{head}; RMSE_re: {FEED_NAMES[_feed(entry[key])]}"


def _feed(condition: dict) -> str:
    """What a Table II condition's reconstruction was fed ("zero" or "mean"); "mean" in reports
    written before the reconstruction followed the context (it was always the mean-fed one)."""
    return condition.get("reconstruction") or "mean"


def context_headers(condition: dict) -> dict[str, str]:
    """Table II column headers that name the context: "RMSE_ge, raw zeros (cm)", "RMSE_re, fed the mean pose (cm)"."""
    gen = CONTEXT_NAMES.get(condition.get("context"), condition.get("context") or "?")
    feed = FEED_NAMES[_feed(condition)]
    return {"rmse_ge": f"RMSE_ge, {gen} (cm)", "rmse_re": f"RMSE_re, {feed} (cm)",
            "pos_rmse_re": f"position RMSE_re, {feed} (cm)"}


def not_peaked(row: dict) -> int:
    """Seeds in which the row's footstep curve has not peaked by the end of the sweep."""
    return int(row.get("footstep_curve", {}).get("not_peaked_seeds", 0))


def _mean(row: dict, key: str):
    entry = row.get("metrics", {}).get(key)
    return None if entry is None else entry.get("mean")


def _round(x: float, decimals: int) -> float:
    return round(float(x), decimals)


def closest_rows(values: list, target: float | None, decimals: int) -> set[int]:
    """Indices of the values closest to ``target`` at the displayed precision (ties: all of them).

    None and non-finite values never win; an empty set when no value qualifies or target is None.
    """
    if target is None or not math.isfinite(target):
        return set()
    t = _round(target, decimals)
    dist = {i: abs(_round(v, decimals) - t) for i, v in enumerate(values) if v is not None and math.isfinite(v)}
    if not dist:
        return set()
    best = min(dist.values())
    return {i for i, d in dist.items() if abs(d - best) < 0.5 * 10.0 ** (-decimals)}


def format_value(entry: dict | None, decimals: int) -> str:
    """``mean ± std`` (std only with several finite per-seed values; ``(n/K seeds)`` when only n of
    the K seeds define the value), ``-`` for a missing value."""
    if entry is None or entry.get("mean") is None:
        return "-"
    text = f"{entry['mean']:.{decimals}f}"
    per_seed = entry.get("per_seed", [])
    finite = [v for v in per_seed if v is not None]
    if len(finite) > 1 and entry.get("std") is not None:
        text += f" ± {entry['std']:.{max(decimals, 1)}f}"
    if 0 < len(finite) < len(per_seed):
        text += f" ({len(finite)}/{len(per_seed)} seeds)"
    return text


def markdown_table(rows: list[dict], columns: tuple[str, ...], names: list[str] | None = None,
                   headers: dict[str, str] | None = None) -> str:
    """One table: the first row is the recorded data, bold marks the model value closest to it.

    ``names`` replaces the rows' model names in the first column, ``headers`` the headers of the
    columns it names. A column ``"KEY:TAG"`` is formatted as the metric ``KEY``. f_est and
    v_tol^95 of a row whose footstep curve has not peaked in the sweep carry ``NOT_PEAKED``.
    """
    headers = headers or {}
    header = "| Model | " + " | ".join(headers.get(c, COLUMNS[c.split(":")[0]][0]) for c in columns) + " |"
    lines = [header, "|" + "---|" * (len(columns) + 1)]
    recorded, models = rows[0], rows[1:]
    bold = {}
    for c in columns:
        _, decimals, rule = COLUMNS[c.split(":")[0]]
        target = _mean(recorded, c) if rule == "recorded" else (0.0 if rule == "zero" else None)
        bold[c] = closest_rows([_mean(r, c) for r in models], target, decimals)
    for i, row in enumerate(rows):
        cells = []
        for c in columns:
            text = format_value(row.get("metrics", {}).get(c), COLUMNS[c.split(":")[0]][1])
            if i > 0 and (i - 1) in bold[c] and text != "-":
                text = f"**{text}**"
            if c in ("f_est", "v_tol95") and not_peaked(row) and text != "-":
                text += f" {NOT_PEAKED}"
            cells.append(text)
        lines.append(f"| {row['model'] if names is None else names[i]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _not_peaked_note(rows: list[dict], v_max: float, names: list[str] | None = None) -> list[str]:
    names = [r["model"] for r in rows] if names is None else names
    flagged = [f"{name} ({not_peaked(r)}/{len(r['footstep_curve']['peaked_per_seed'])} seeds)"
               for r, name in zip(rows, names) if not_peaked(r)]
    if not flagged:
        return []
    return ["", f"{NOT_PEAKED} The footstep curve has not peaked by the end of the sweep ({v_max:g} cm/s): "
                "f_max, v_tol^95 and f_est are set by where the sweep stops, not by the motion: "
                + ", ".join(flagged) + "."]


def _worst_note(rows: list[dict], n: int = 4) -> list[str]:
    lines = []
    for r in rows[1:]:
        frames = r.get("worst_frames", [])[:n]
        if frames:
            lines.append(f"- {r['model']}: " + "; ".join(
                f"clip {w['clip']} seed {w['seed']} frame {w['clip_frame']} ({w['bone']} {w['rel_error']:.0%} off)"
                for w in frames))
    return ["", "Worst generated frames (largest relative bone error; frame index within the clip):", ""] + lines \
        if lines else []


def summary_rows(report: dict) -> tuple[list[dict], list[str]]:
    """The rows of ``summary_table`` and their names ("model, sampler"; a "paper" row also names
    the DDPM steps it ran: "[DDPM-8]")."""
    rows, names = [], []
    steps = schedule_steps(report)
    for entry in report["settings"]:
        table = entry["complete"]["rows"]
        if not rows:
            rows.append(table[0])
            names.append(table[0]["model"])
        name = entry.get("setting", {}).get("name", entry.get("slug"))
        for r in table[1:]:
            rows.append(r)
            ran = f" [DDPM-{steps[r['model']]}]" if name == "paper" and steps.get(r["model"]) else ""
            names.append(f"{r['model']}, {r.get('sampler', {}).get('label', entry['label'])}{ran}"
                         + (" [default]" if name == "default" else ""))
    return rows, names


def style_summary_rows(report: dict, condition: str = "complete") -> list[tuple[str, int, list[dict], list[str]]]:
    """Per recorded style (``--by-style``): (style, clips, rows, names) of ``condition`` over every
    setting, as ``summary_rows`` gives them for all clips (the style's recorded data first; each
    name starts with the style). Empty for a report without per-style rows."""
    out: dict[str, tuple[int, list[dict], list[str]]] = {}
    steps = schedule_steps(report)
    for entry in report["settings"]:
        name = entry.get("setting", {}).get("name", entry.get("slug"))
        for group in entry.get("by_style") or []:
            if condition not in group:
                continue
            style, table = group["style"], group[condition]["rows"]
            if style not in out:
                out[style] = (group["clips"], [table[0]], [f"{style}: {table[0]['model']}"])
            for r in table[1:]:
                ran = f" [DDPM-{steps[r['model']]}]" if name == "paper" and steps.get(r["model"]) else ""
                out[style][1].append(r)
                out[style][2].append(f"{style}: {r['model']}, {r.get('sampler', {}).get('label', entry['label'])}"
                                     f"{ran}" + (" [default]" if name == "default" else ""))
    return [(style, n, rows, names) for style, (n, rows, names) in out.items()]


def style_table(report: dict, condition: str, columns: tuple[str, ...], headers: dict[str, str] | None = None) -> str:
    """One table of every style's rows (``style_summary_rows``), style by style: each style's
    recorded data first, bold = the value closest to that style's recorded one (as ``markdown_table``)."""
    lines = []
    for style, n, rows, names in style_summary_rows(report, condition):
        names = [f"{names[0]} ({n} clips)"] + names[1:]
        table = markdown_table(rows, columns, names, headers).split("\n")
        lines += table if not lines else table[2:]  # one header for all styles
    return "\n".join(lines)


def schedule_steps(report: dict) -> dict[str, int]:
    """Model label -> its diffusion schedule's length S (models without one, MoGlow, left out)."""
    return {m["label"]: int(m["diffusion_steps"]) for m in report.get("models", []) if m.get("diffusion_steps")}


def paper_sampler_note(report: dict) -> str:
    """What the "paper" setting ran for each model: DDPM over its own schedule, which is the
    paper's 100 steps only for a model trained on S = 100."""
    steps = schedule_steps(report)
    if not steps:
        return ""
    ran = ", ".join(f"{label}: DDPM over S = {s} steps" for label, s in steps.items())
    off = [label for label, s in steps.items() if s != PAPER_STEPS]
    text = f"`paper` = the paper's Algorithm 2 (DDPM over the model's whole schedule, one frame kept per step): {ran}."
    if off:
        text += (f" The paper's schedule has S = {PAPER_STEPS} steps: these rows are DDPM-{steps[off[0]]}"
                 if len({steps[label] for label in off}) == 1 else
                 f" The paper's schedule has S = {PAPER_STEPS} steps: these rows are not")
        text += f" over the model's own schedule, not the paper's {PAPER_STEPS}-step sampler."
    return text


def model_details(m: dict) -> str:
    """One model as measured: kind, size and training budget (a MoGlow row names its LSTM width
    against the published model's and its training steps)."""
    info, tr = m.get("model") or {}, m.get("training") or {}
    parts = []
    if m.get("kind") == "moglow":
        hidden = info.get("hidden")
        parts.append(f"MoGlow `{info.get('preset', '?')}` preset: K = {info.get('flow_steps', '?')} flow steps, "
                     f"{info.get('lstm_layers', '?')}-layer coupling LSTMs of width {hidden}"
                     + (f" (the published model: {PUBLISHED_MOGLOW_HIDDEN})"
                        if hidden and hidden != PUBLISHED_MOGLOW_HIDDEN else ""))
        if info.get("pose_dropout") is not None:
            parts.append(f"pose dropout {info['pose_dropout']:g}")
    else:
        name = " ".join(str(x) for x in (info.get("name"), info.get("version")) if x)
        parts.append(" ".join(x for x in (name, f"`{info['preset']}` preset" if info.get("preset") else "") if x)
                     or m.get("kind", "model"))
        if m.get("diffusion_steps"):
            parts.append(f"S = {m['diffusion_steps']} diffusion steps")
    if tr.get("steps"):
        parts.append(f"{tr['steps']} training steps")
    return f"{m['label']}: " + ", ".join(p for p in parts if p)


def context_table(entry: dict) -> str:
    """Table II's bone-length columns under every context of one setting, each named: RMSE_ge per
    generation context, RMSE_re per reconstruction feed (empty when only one context was run)."""
    keys = [k for k in conditions(entry) if k != "complete"]
    if len(keys) < 2:
        return ""
    columns, headers, metrics = [], {}, [dict() for _ in entry[keys[0]]["rows"]]
    feeds_done = set()
    for key in keys:
        cond = entry[key]
        h = context_headers(cond)
        col = f"rmse_ge:{cond['context']}"
        columns.append(col)
        headers[col] = h["rmse_ge"]
        for i, r in enumerate(cond["rows"]):
            metrics[i][col] = r.get("metrics", {}).get("rmse_ge")
    for key in keys:
        cond = entry[key]
        feed = _feed(cond)
        if feed in feeds_done:
            continue
        feeds_done.add(feed)
        col = f"rmse_re:{feed}"
        columns.append(col)
        headers[col] = context_headers(cond)["rmse_re"]
        for i, r in enumerate(cond["rows"]):
            metrics[i][col] = r.get("metrics", {}).get("rmse_re")
    rows = [{"model": r["model"], "recorded": r.get("recorded", False), "metrics": m}
            for r, m in zip(entry[keys[0]]["rows"], metrics)]
    return markdown_table(rows, tuple(columns), headers=headers)


def summary_table(report: dict) -> str:
    """Every model under every setting in one table (complete input): the default sampler beside
    the paper's, recorded data first."""
    rows, names = summary_rows(report)
    return markdown_table(rows, SUMMARY, names)


def markdown_report(report: dict, figures: dict[str, list[str]] | None = None) -> str:
    """The whole report.md: data and protocol, then per setting Table I and II and their figures."""
    d, p = report["data"], report["protocol"]
    seeds = p["seeds"]
    which = ("the test takes of a split by take, whole takes held back"
             if d.get("split") == "take" else "the training's held-back test segments")
    lines = [
        "# MoDiff evaluation",
        "",
        f"Data: `{d['file']}`, {d['clips']} test clips ({which}: "
        f"{', '.join(d['sources'])}) of {d['frames']} frames at {d['fps']:g} fps "
        f"(skeleton {d['skeleton']}); each clip conditioned on its first {d['history_frames']} recorded frames and "
        f"its recorded controls, {d['generated_frames']} frames generated; {seeds} seed(s) per clip."
        + training_overlap_note(d) + styles_note(report),
        "",
        f"Footsteps: a heel is in contact while its horizontal speed in the world frame is below v_tol, swept over "
        f"{p['v_tols'][0]:g}..{p['v_tols'][-1]:g} cm/s; v_tol^95 = the smallest swept v_tol whose total "
        f"footstep count reaches {p['fraction']:.0%} of the sweep's maximum (f_max); f_est = the total count "
        f"over all clips at v_tol^95; μ, σ = mean and std of the step durations there (s). "
        f"RMSE = bone-length RMSE against the recorded clip's bone lengths. Values are means over seeds "
        f"(± std over seeds). Definitions: docs/EVALUATION.md.",
        "",
        "Models: " + ", ".join(f"{m['label']} ({m['kind']} `{m['path']}`)" for m in report["models"]) + ".",
        "",
        "As measured: " + "; ".join(model_details(m) for m in report["models"]) + ".",
        "",
        f"Frames: the generated frames, each against the recorded clip's mean bone lengths; a frame is off when "
        f"some bone is more than 15% off (`bones_off_15`: the fraction of such frames; worst: the largest relative "
        f"error of any frame). Foot skating at {d['fps']:g} fps, positions in "
        f"{'metres' if d.get('unit_cm', 100) == 100 else str(d.get('unit_cm')) + ' cm units'}: ours = mean heel "
        f"speed (heels: {', '.join(d.get('heel_joints', []))}) while below {p['skate_height_cm']:g} cm, cm/s; CAMDM, "
        f"GMD and DART use the toe joints ({', '.join(d.get('toe_joints', []))}"
        + ("; this skeleton has no toes: its toes are its ankles" if d.get("toe_joints") == d.get("heel_joints") else "")
        + "): CAMDM = mean horizontal displacement of toes below 1 cm (above the lowest toe) / mean root "
        "displacement; GMD = fraction of frames in which a toe below 5 cm moves faster than 0.5 m/s (instant and "
        "5-frame mean); DART = displacement x (2 - 2^clamp(h / 3 cm, 0, 1)) x fps, m/s; jerk = mean norm of the "
        "third difference x fps³, m/s³, all joints. f_est_rel = f_est / the recorded data's peak count (f_max).",
    ]
    if report["settings"]:
        rows, names = summary_rows(report)
        lines += ["", "## Summary: every model under every sampler setting (complete input)", "",
                  markdown_table(rows, SUMMARY, names)]
        lines += _not_peaked_note(rows, p["v_tols"][-1], names)
    by_style = style_table(report, "complete", SUMMARY) if report["settings"] else ""
    if by_style:
        lines += ["", "## By style: every model under every sampler setting, on the test clips of each style "
                  "(complete input)", "",
                  "Each style's rows are measured on that style's test clips alone, the style's recorded data first "
                  "(f_est and f_max are totals over those clips; f_est_rel against that style's recorded peak); "
                  "a styled model generated every clip in the clip's recorded style.", "", by_style]
        groups = style_summary_rows(report, "complete")
        lines += _not_peaked_note([r for g in groups for r in g[2]], p["v_tols"][-1], [n for g in groups for n in g[3]])
        inc = report["settings"][0].get("incomplete")
        if inc is not None:
            lines += ["", f"### By style: {condition_title(report['settings'][0], 'incomplete')}", "",
                      style_table(report, "incomplete", ("f_est", "v_tol95", "rmse_ge", "rmse_re", "bones_off_15"),
                                  context_headers(inc))]
    for entry in report["settings"]:
        lines += ["", f"## Sampler {entry['label']}"]
        if entry.get("setting", {}).get("name") == "paper" and paper_sampler_note(report):
            lines += ["", paper_sampler_note(report)]
        for condition in conditions(entry):
            rows = entry[condition]["rows"]
            main, extra = (TABLE_I, EXTRA_I) if condition == "complete" else (TABLE_II, EXTRA_II)
            headers = None if condition == "complete" else context_headers(entry[condition])
            lines += ["", f"### {condition_title(entry, condition)}", "", markdown_table(rows, main, headers=headers)]
            lines += _not_peaked_note(rows, p["v_tols"][-1])
            lines += ["", "Additional metrics (foot skating: mean heel speed while the heel is below "
                      f"{p['skate_height_cm']:g} cm; diversity: mean pairwise distance between seeds):", "",
                      markdown_table(rows, extra, headers=headers), "",
                      "Frames and foot skating under the field's definitions:", "",
                      markdown_table(rows, FRAMES + SKATING)]
            lines += _worst_note(rows)
            for fig in (figures or {}).get(f"{entry['slug']}/{condition}", []):
                lines += ["", f"![{fig}]({fig})"]
        by_context = context_table(entry)
        if by_context:
            lines += ["", "### Table II by context: what the missing right arm was", "",
                      "RMSE_ge: generated from the history with the arm as named; RMSE_re: the paper's reconstruction "
                      "(forward, then backward in time) with its forward pass fed the arm as named "
                      "(docs/EVALUATION.md, \"Protocol\").", "", by_context]
    return "\n".join(lines) + "\n"


def styles_note(report: dict) -> str:
    """A sentence on the test clips' recorded styles and which models generated in them (empty
    for data without style labels)."""
    styles = report["data"].get("styles")
    if not styles:
        return ""
    styled = [m["label"] for m in report.get("models", []) if m.get("styles")]
    return (" Recorded styles of the test clips: " + ", ".join(f"{k} {v}" for k, v in styles.items()) + " clips; "
            + (f"{', '.join(styled)} generated each clip in its recorded style." if styled
               else "no model takes a style."))


def training_overlap_note(d: dict) -> str:
    """A sentence on the test clips that the training's segment split trained on (empty when none,
    or when the report does not say)."""
    parts = d.get("training_split")
    if not parts:
        return ""
    trained = parts.get("train") or []
    if not trained:
        return (" None of these clips is in the training part of the training's split by segment (the same fractions "
                "and seed)." if d.get("split") == "take" else "")
    return (f" **{len(trained)} of these {d['clips']} clips are in the training part of the training's split by "
            f"segment** (the same fractions and seed; clips {', '.join(str(i) for i in trained)}): a model trained "
            "on that split, as the shipped default is, has trained on them, so its rows on them measure how it fits "
            "its training takes, not how it generalizes to unseen ones.")


# ---------------------------------------------------------------------------------------------
# Figures


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colors(n: int):
    plt = _pyplot()
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def plot_footsteps(rows: list[dict], v_tols: list[float], fraction: float, path: Path, title: str) -> Path:
    """f_est against v_tol for every row (the paper's Fig. 3), v_tol^95 marked with a black dot."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    v = np.asarray(v_tols, float)
    for row, color in zip(rows, ["black"] + _colors(len(rows) - 1)):
        curve = np.asarray(row.get("curve", {}).get("mean", []), float)
        if curve.size != v.size:
            continue
        std = np.asarray(row["curve"]["std"], float)
        lw, ls = (2.2, "-") if row.get("recorded") else (1.6, "-")
        ax.plot(v, curve, ls, color=color, lw=lw, label=row["model"])
        if np.any(std > 0):
            ax.fill_between(v, curve - std, curve + std, color=color, alpha=0.15, lw=0)
        v95 = M.v_tol_at_fraction(v, curve, fraction)
        if np.isfinite(v95):
            ax.plot([v95], [curve[np.argmax(v == v95)]], "o", color="black", ms=6, zorder=5)
    ax.plot([], [], "o", color="black", label=f"$v_{{tol}}^{{{round(fraction * 100)}}}$")
    ax.set_xlabel("$v_{tol}$ (cm/s)")
    ax.set_ylabel("$f_{est}$ (footsteps, all test clips)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_bone_errors(rows: list[dict], bone_names: list[str], path: Path, title: str) -> Path:
    """Bone-length RMSE (cm) per bone, one bar per row (the recorded data in grey: its own spread)."""
    plt = _pyplot()
    models = [r for r in rows if r.get("per_bone_rmse")]
    n_b = len(bone_names)
    fig, ax = plt.subplots(figsize=(7.0, 0.32 * n_b * max(1, len(models)) ** 0.5 + 1.6), dpi=120)
    height = 0.8 / max(1, len(models))
    y = np.arange(n_b)
    colors = ["0.55" if r.get("recorded") else c for r, c in zip(models, _colors(len(models)))]
    for i, (row, color) in enumerate(zip(models, colors)):
        offset = (i - (len(models) - 1) / 2) * height
        ax.barh(y + offset, row["per_bone_rmse"], height=height, color=color, label=row["model"])
    ax.set_yticks(y)
    ax.set_yticklabels(bone_names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("bone-length RMSE (cm)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    if models:
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _side(skeleton: Skeleton) -> list[str]:
    side = ["c"] * skeleton.num_joints
    for left, right in skeleton.pairs:
        side[left], side[right] = "l", "r"
    return side


def plot_snapshots(
    examples: dict[str, np.ndarray],
    skeleton: Skeleton,
    history_frames: int,
    path: Path,
    title: str,
    highlight: list[int] | None = None,
    snapshots: int = 9,
) -> Path:
    """Side views (forward to the right, up) of evenly spaced frames, one strip per motion.

    Args:
        examples: label -> ``(T, P)`` poses (the recorded clip first); history frames are shaded.
        highlight: joints drawn in green in the history frames (the reconstructed right arm).
    """
    plt = _pyplot()
    labels = list(examples)
    T = min(len(e) for e in examples.values())
    # Two history frames (the first and the last), then evenly spaced generated frames.
    rest = np.linspace(min(history_frames, T - 1), T - 1, max(1, snapshots - 2)).round().astype(int)
    frames = np.unique(np.concatenate([[0, max(history_frames - 1, 0)], rest]))
    # Scale from the recorded motion, so that a model whose joints fly away cannot shrink it.
    ref = M.positions(examples[labels[0]][frames])  # (n, J, 3)
    spacing = max(1.4 * float(np.ptp(ref[..., 2], axis=-1).max()), 0.6 * float(ref[..., 1].max()), 0.3)
    top = 1.15 * float(ref[..., 1].max()) + 0.05
    bottom = -0.18 * top
    hl = set(highlight or [])
    inch = 0.95  # width of one snapshot
    row_h = inch * (top - bottom) / spacing
    fig, axes = plt.subplots(len(labels), 1, figsize=(inch * len(frames) + 0.5, row_h * len(labels) + 0.5),
                             dpi=130, squeeze=False)
    for ax, label in zip(axes[:, 0], labels):
        pos = M.positions(examples[label])  # (T, J, 3)
        for i, f in enumerate(frames):
            x0 = i * spacing
            if f < history_frames:
                ax.axvspan(x0 - spacing / 2, x0 + spacing / 2, color="0.92", lw=0)
            green = hl if f < history_frames and not label.startswith("Recorded") else set()
            _draw_pose(ax, pos[f], x0, skeleton, green)
            ax.text(x0, bottom * 0.35, f"t={f}", ha="center", va="top", fontsize=6)
        _strip_axes(ax, len(frames), spacing, bottom, top, label)
    note = "grey: given history; blue/red: left/right limbs" + ("; green: reconstructed" if hl else "")
    fig.suptitle(f"{title}\n({note})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _draw_pose(ax, pos: np.ndarray, x0: float, skeleton: Skeleton, green: set[int] = frozenset(),
               color: str | None = None) -> None:
    """Side view of one pose ``(J, 3)`` (forward z to the right, y up) centred at ``x0``."""
    side = _side(skeleton)
    colors = {"l": "tab:blue", "r": "tab:red", "c": "0.35"}
    for parent, child in skeleton.bones():
        c = "tab:green" if child in green else (color or colors[side[child]])
        ax.plot(x0 + pos[[parent, child], 2] - pos[0, 2], pos[[parent, child], 1], color=c, lw=1.4)


def _strip_axes(ax, n: int, spacing: float, bottom: float, top: float, label: str) -> None:
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_xlim(-spacing / 2, (n - 0.5) * spacing)
    ax.set_ylim(bottom, top)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_ylabel(label, fontsize=8)
    for sp in ax.spines.values():
        sp.set_visible(False)


def plot_worst_frames(worst: dict[str, list], skeleton: Skeleton, path: Path, title: str) -> Path:
    """The worst generated frames of every model beside the recorded pose of the same frame.

    Args:
        worst: label -> ``[(recorded (P,), generated (P,), caption)]``, worst first (4 drawn).
    Returns:
        ``path``. One row per model: for each frame, the recorded pose (grey) and the generated
        one (left/right limbs blue/red) side by side, with the clip, seed, frame and error.
    """
    plt = _pyplot()
    labels = [k for k, v in worst.items() if v]
    n = max((min(4, len(worst[k])) for k in labels), default=1)
    ref = np.stack([M.positions(r[None])[0] for k in labels for r, _, _ in worst[k][:4]]) if labels \
        else np.zeros((1, skeleton.num_joints, 3))
    spacing = max(1.4 * float(np.ptp(ref[..., 2], axis=-1).max()), 0.6 * float(ref[..., 1].max()), 0.3)
    top = 1.6 * float(ref[..., 1].max()) + 0.05  # room for a stretched bone
    bottom = -0.5 * top
    inch = 0.95
    fig, axes = plt.subplots(max(1, len(labels)), 1, dpi=130, squeeze=False,
                             figsize=(inch * 2 * n + 0.5, inch * (top - bottom) / spacing * max(1, len(labels)) + 0.6))
    for ax, label in zip(axes[:, 0], labels or ["(no model)"]):
        for i, (rec, gen, caption) in enumerate(worst.get(label, [])[:4]):
            _draw_pose(ax, M.positions(np.asarray(rec)[None])[0], 2 * i * spacing, skeleton, color="0.6")
            _draw_pose(ax, M.positions(np.asarray(gen)[None])[0], (2 * i + 1) * spacing, skeleton)
            ax.text((2 * i + 0.5) * spacing, bottom * 0.3, caption, ha="center", va="top", fontsize=5)
        _strip_axes(ax, 2 * n, spacing, bottom, top, label)
    fig.suptitle(f"{title}\n(worst generated frames: grey = recorded pose of that frame, then the generated one)",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_rollout_rate(report: dict, path: Path) -> Path:
    """Footstep rate over a long rollout (``long_rollout.run_rollout``'s report): the mean over
    rollouts per window (band: ± one std across rollouts), the recorded rate and its ± tolerance band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 3.8), dpi=120)
    t = np.asarray(report["window_starts_s"], float) + report["window_s"] / 2  # window centres
    mean, std = np.asarray(report["window_rate_mean"], float), np.asarray(report["window_rate_std"], float)
    lo, hi = report["band"]
    ax.axhspan(lo, hi, color="0.85", lw=0, label=f"recorded ±{report['tolerance']:.0%}")
    ax.axhline(report["recorded_rate"], color="black", lw=1.6, label=f"recorded ({report['recorded_rate']:.2f}/s)")
    if t.size:
        ax.plot(t, mean, "-o", color="tab:red", lw=1.6, ms=3,
                label=f"rollout, {report['window_s']:g} s windows (whole: {report['whole_rate']:.2f}/s)")
        ax.fill_between(t, mean - std, mean + std, color="tab:red", alpha=0.15, lw=0)
    ax.set_xlim(0, report["seconds"])
    ax.set_ylim(bottom=0)
    ax.set_xlabel("time after the history (s), window centre")
    ax.set_ylabel("footsteps per second (both heels)")
    verdict = "within" if report["stays_within"] else "NOT within"
    ax.set_title(f"{report['model']['label']}, {report['sampler']['label']}: {verdict} the band", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(result, out_dir: str | Path, skeleton: Skeleton) -> list[Path]:
    """Write report.json, the figures and report.md into ``out_dir`` (created).

    Args:
        result: an ``EvalResult`` from ``model.eval.protocol.evaluate``.
        skeleton: the data's skeleton (bone names and snapshot drawing).
    Returns:
        The paths written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = result.report
    written, figures = [], {}
    p = report["protocol"]
    T_h = report["data"]["history_frames"]
    arm = M.right_arm_joints(skeleton)
    for entry in report["settings"]:
        for condition in conditions(entry):
            rows = entry[condition]["rows"]
            stem = f"{entry['slug']}_{condition}"
            kind = "complete" if condition == "complete" else "incomplete"
            title = f"{TITLES[kind].split(':')[0]}, {condition.replace('_', ' ')} input, sampler {entry['label']}"
            names = []
            written.append(plot_footsteps(rows, p["v_tols"], p["fraction"], out / f"footsteps_{stem}.png", title))
            written.append(plot_bone_errors(rows, report["bones"], out / f"bones_{stem}.png", title))
            names += [f"footsteps_{stem}.png", f"bones_{stem}.png"]
            examples = result.examples.get((entry["slug"], condition))
            if examples:
                written.append(plot_snapshots(examples, skeleton, T_h, out / f"snapshots_{stem}.png", title,
                                              highlight=arm if kind == "incomplete" else None))
                names.append(f"snapshots_{stem}.png")
            worst = getattr(result, "worst", {}).get((entry["slug"], condition))
            if worst:
                written.append(plot_worst_frames(worst, skeleton, out / f"worst_{stem}.png", title))
                names.append(f"worst_{stem}.png")
            figures[f"{entry['slug']}/{condition}"] = names
    report = dict(report, figures=figures)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    (out / "report.md").write_text(markdown_report(report, figures), encoding="utf-8")
    written += [out / "report.json", out / "report.md"]
    log.info("report written to %s (%d files)", out, len(written))
    return written
