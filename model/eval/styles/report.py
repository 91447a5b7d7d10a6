"""The report of the styles evaluation: report.json (JSON-ready, NaN as null) and report.md, whose
every table row says what was measured (variant, sampler, seeds)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.eval.styles.classifier import SELECT_TOLERANCE
from model.eval.styles.gait import CADENCE_SENSITIVITY
from model.eval.styles.windows import FEATURE_SETS


def clean(x):
    """JSON-ready: numpy scalars to Python, NaN and inf to None."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def write(out: Path, report: dict) -> None:
    """``report.json`` and ``report.md`` of ``report`` (``clean``ed) into ``out``."""
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    (out / "report.md").write_text(markdown(report), encoding="utf-8")


def _f(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def _ms(d, fmt="{:.2f}"):
    """``mean ± std`` over seeds of a ``generation.seed_summary`` (the std only with several seeds)."""
    if d is None or d.get("mean") is None:
        return "-"
    spread = d.get("std") not in (None, 0.0) and len(d.get("per_seed", [])) > 1
    return fmt.format(d["mean"]) + (f" ± {fmt.format(d['std'])}" if spread else "")


def _yes(x) -> str:
    return "-" if x is None else "yes" if x else "NO"


def markdown(r: dict) -> str:
    """report.md: every table row says what was measured (variant, sampler, seeds)."""
    names = r["model"]["styles"]
    seeds, sampler = r["seeds"], r["sampler"]
    c = r["classifier"]
    ch = c["chosen"]
    L = [f"# Styles: {r['model']['bundle']}", "",
         f"Bundle `{r['model']['bundle']}` ({r['model'].get('name', '')}), styles {', '.join(names)} (default "
         f"{r['model']['default_style']}, changes ramp over {r['model']['ramp_frames']} frames); data "
         f"`{r['data']['file']}` ({r['data']['skeleton']}, {r['data']['fps']:g} fps). Split "
         f"`split_data(data, {tuple(r['data']['split']['fractions'])}, seed={r['data']['split']['seed']})`: "
         f"{r['data']['split']['takes']['train']} train / {r['data']['split']['takes']['val']} val / "
         f"{r['data']['split']['takes']['test']} test takes; {r['data']['split']['test_takes_generated']} test takes "
         f"generated from. Sampler: {sampler}; {seeds} seed(s) per take (seed = (seed0 + k) x 1000003 + the take's "
         f"first clip, the same for every requested style). Variants: "
         + "; ".join(f"**{k}** = {v}" for k, v in r["variants"].items()) + "."
         + (" **The validation takes stand in for the test takes here** (`--part val`: a run that chooses a "
            "setting; every \"test\" below is a validation take)." if r["data"]["split"].get("part") == "val" else ""),
         "",
         "## 1. Style accuracy", "",
         f"Classifier: {ch['kind']}" + (f" ({ch['hidden']} tanh units)" if ch["hidden"] else "") +
         f", L2 {ch['l2']:g}, on {ch['feature_dim']} features ({FEATURE_SETS[ch['features']]}) of "
         f"{r['windows']['frames']}-frame windows every {r['windows']['stride']} frames, standardised on the "
         f"{c['training_windows']} recorded training windows; chosen on the recorded validation windows (the "
         f"simplest setting within {SELECT_TOLERANCE:g} of the best balanced accuracy; "
         f"{c['validation']['windows']} windows, accuracy {c['validation']['accuracy']:.3f}) among "
         + ", ".join(f"{x['kind']} {x['l2']:g}: {x['val_balanced_accuracy']:.3f}" for x in c["selection_on_validation"])
         + f". Test and generated windows start at {r['windows']['generated_start']}. Generated: every test take's "
         "history and recorded controls, each style requested; *matched* = the requested style is the take's own, "
         "*cross* = another. Target: generated accuracy >= "
         f"{r['targets']['accuracy_ratio']:.0%} of the recorded test accuracy.", ""]
    for v, label in r["variants"].items():
        a = r["accuracy"][v]["body"]
        L += [f"**Generated: {label}; {sampler}; {seeds} seed(s); body features.**", "",
              "| style | recorded test accuracy (windows) | generated accuracy (windows) | ratio | target met | "
              "matched | cross |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for n in names:
            s = a["per_style"][n]
            L.append(f"| {n} | {_f(s['recorded'], '{:.2f}')} ({s['recorded_windows']}) | {_ms(s['generated'])} "
                     f"({s['generated_windows']}) | {_f(s['ratio'])} | {_yes(s['target_met'])} | "
                     f"{_ms(s['generated_matched'])} | {_ms(s['generated_cross'])} |")
        L.append(f"| **all** | {_f(a['recorded'])} ({a['recorded_windows']}) | {_ms(a['generated'])} "
                 f"({a['generated_windows']}) | {_f(a['ratio'])} | {_yes(a['target_met'])} | "
                 f"{_ms(a['generated_matched'])} | {_ms(a['generated_cross'])} |")
        L += ["", f"Cross-style windows classified as the history take's own style: "
                  f"{_ms(a['cross_classified_as_history_style'])}.", ""]
    L += [f"Shuffled-label control (take labels permuted among the training takes, same settings): test accuracy "
          f"{c['shuffled_label_control']['test_accuracy']:.3f} "
          f"(chance {c['shuffled_label_control']['chance']:.3f}).", "",
          f"With the root motion too ({FEATURE_SETS['body+root']}; chosen {c['body+root']['chosen']['kind']} "
          f"{c['body+root']['chosen']['l2']:g}), whose speed and turn the controls set, so a cross-style request "
          "reads partly as its history's style:", "",
          "| body + root features | recorded test | generated, all | matched | cross "
          "| cross read as the history's style |",
          "| --- | --- | --- | --- | --- | --- |"]
    for v, label in r["variants"].items():
        a = r["accuracy"][v]["body+root"]
        L.append(f"| {label} | {_f(a['recorded'])} | {_ms(a['generated'])} | {_ms(a['generated_matched'])} | "
                 f"{_ms(a['generated_cross'])} | {_ms(a['cross_classified_as_history_style'])} |")
    L += ["", "![recorded](confusion_recorded.png) " + " ".join(f"![{v}](confusion_generated_{v}.png)"
                                                               for v in r["variants"]), ""]
    g = r["gait"]
    L += ["## 2. Walking speed and cadence per style", "",
          f"Walking test takes (content without `run`), generated with their own style, history and recorded controls "
          f"({sampler}; {seeds} seed(s), mean ± std over seeds), against the same frames recorded (the generated "
          f"frames and the seam before them). Speed: mean root speed from the root trajectory (m/s); the controls set "
          f"it, so generated = recorded by construction. Cadence: steps per minute from heel contacts "
          f"(`metrics.footstep_onsets`: heel speed below **{g['v_tol_cm_s']:g} cm/s** for >= {g['min_frames']} "
          f"samples), one step per change of heel, 60 / the mean interval between steps. Stride speed: mean "
          f"stride length (same heel, consecutive contacts) x cadence / 120, the speed the feet imply. Target: "
          f"within ±{r['targets']['speed_cadence_tolerance']:.0%}.", "",
          "| style (takes) | variant | speed recorded / generated (m/s) | cadence recorded / generated (steps/min) "
          "| ratio | within | stride speed recorded / generated (m/s) | ratio |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n in names:
        e = g["per_style"][n]
        if not e.get("takes"):
            L.append(f"| {n} (0) | - | - | - | - | - | - | - |")
            continue
        rec = e["recorded"]
        for v in r["variants"]:
            x = e["generated"][v]
            L.append(f"| {n} ({e['takes']}) | {r['variants'][v]} | {_f(rec['speed_m_s'])} / {_ms(x['speed'])} | "
                     f"{_f(rec['cadence_spm'], '{:.0f}')} / {_ms(x['cadence'], '{:.0f}')} | "
                     f"{_f(x['ratio']['cadence'])} | "
                     f"{'yes' if x['cadence_within'] else 'NO'} | {_f(rec['stride_speed_m_s'])} / "
                     f"{_ms(x['stride_speed'])} | {_f(x['ratio']['stride_speed'])} |")
    if g["sensitivity"]:
        L += ["", "Recorded cadence at other tolerances (steps/min, "
              + " / ".join(f"{v:g}" for v in CADENCE_SENSITIVITY)
              + " cm/s): " + "; ".join(f"{n} " + " / ".join(_f(x, '{:.0f}') for x in s.values())
                                        for n, s in g["sensitivity"].items()) + "."]
    ro = r["rollout"]
    speeds_text = ("each style at its recorded walking speed and turn rate (training takes)" if ro["speeds"] == "style"
                   else "the default command speeds")
    L += ["", f"## 3. {ro['seconds']:g} s rollouts per style", "",
          "From a test walking take's history of each style, commands "
          + ", ".join(f"{a} {b}" for a, b in ro["commands"]) + " frames (`model.runtime.commands` at the bundle's fps "
          f"and control sign; {speeds_text}); "
          f"{sampler}; {seeds} seed(s). Cadence as in 2 in consecutive {ro['window_s']:g} s windows, against the "
          f"style's recorded test cadence (target ±{ro['tolerance']:.0%} in every window); frames with a bone more "
          f"than {r['targets']['bone_off']:.0%} off its recorded length (target: none); footstep rate of "
          "`long_rollout.rate_check` (both heels' footsteps per second at the same tolerance, whole rollout / "
          "recorded).", ""]
    nw = max((len(e["network"]["windows"]) for e in ro["per_style"].values()), default=0)
    head = " | ".join(f"cadence {i * ro['window_s']:g}-{(i + 1) * ro['window_s']:g} s" for i in range(nw))
    L += [f"| style | variant | recorded cadence | {head} | all windows within | frames with a bone > 15% off | "
          "footstep rate ratio |", "| --- | --- | --- | " + "--- | " * nw + "--- | --- | --- |"]
    for n in names:
        e = ro["per_style"][n]
        for v in r["variants"]:
            x = e[v]
            cells = " | ".join(f"{_f(w['cadence_spm'], '{:.0f}')} ({_f(w['ratio'])})" for w in x["windows"])
            fr = x.get("footstep_rate") or {}
            L.append(f"| {n} | {r['variants'][v]} | {_f(e['recorded_cadence_spm'], '{:.0f}')} | {cells} | "
                     f"{'yes' if x['cadence_within_all_windows'] else 'NO'} | {x['frames_bone_off']} / {x['frames']} | "
                     f"{_f(fr.get('whole_ratio'))} |")
    if r["gifs"]:
        L += ["", "## 4. GIFs", ""]
        for key, gi in r["gifs"].items():
            L += [f"![{key}]({gi['file']})", "",
                  f"`{gi['file']}`: {gi['panels']} panel(s), {gi['frames']} frames at {gi['gif_fps']:g} fps, "
                  f"{gi['bytes'] / 1e6:.2f} MB; {gi['what']}.", ""]
    return "\n".join(L) + "\n"
