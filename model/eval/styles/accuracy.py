"""Style accuracy: the classifier fitted on recorded windows, its accuracy on recorded test windows
and on the windows generated for each requested style, with their confusion matrices."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.eval import metrics as M
from model.eval.styles.classifier import (accuracy, balanced_accuracy, confusion_matrix, fit_classifier, recalls,
                                          select_classifier, shuffled_labels)
from model.eval.styles.figures import plot_confusion
from model.eval.styles.generation import VARIANT_LABELS, VARIANTS, seed_summary
from model.eval.styles.windows import FEATURE_SETS, features, windows_of

log = logging.getLogger(__name__)

ACCURACY_RATIO = 0.8  # target: generated accuracy >= 80% of the recorded test accuracy


@dataclass
class RecordedFit:
    """The classifiers of each feature set, fitted on the recorded training windows and chosen on
    the validation windows, with their confusion matrices on the recorded test windows."""

    classifiers: dict  # feature set -> StyleClassifier
    selection: dict  # feature set -> validation table of select_classifier
    recorded: dict  # feature set -> (K, K) confusion on the recorded test windows
    validation: np.ndarray  # (K, K) the body classifier's confusion on the validation windows
    shuffled: np.ndarray  # (K, K) the shuffled-label control's confusion on the test windows
    training_windows: int

    def report(self) -> dict:
        """report.json's ``classifier`` section."""
        clf, K = self.classifiers["body"], len(self.validation)
        return {"chosen": clf.describe(), "selection_on_validation": self.selection["body"],
                "validation": {"accuracy": accuracy(self.validation),
                               "balanced_accuracy": balanced_accuracy(self.validation),
                               "windows": int(self.validation.sum())},
                "training_windows": self.training_windows,
                "body+root": {"chosen": self.classifiers["body+root"].describe(),
                              "selection_on_validation": self.selection["body+root"]},
                "shuffled_label_control": {"test_accuracy": accuracy(self.shuffled),
                                           "chance": 1.0 / K, "confusion": self.shuffled.tolist()},
                "confusion_recorded": self.recorded["body"].tolist(),
                "confusion_recorded_body_root": self.recorded["body+root"].tolist()}


def fit_recorded(parts: dict, names, fps: float, opts, skip0: int) -> RecordedFit:
    """Fit and choose a classifier per feature set on the recorded windows of ``parts`` (train, val,
    test ``Takes``; validation and test windows from frame ``skip0`` on), and the shuffled-label control."""
    K = len(names)
    label = {n: i for i, n in enumerate(names)}
    W, S = opts.window, opts.stride
    win = {p: windows_of(t.poses, t.controls, np.array([label[s] for s in t.style], np.int64), W, S,
                         0 if p == "train" else skip0) for p, t in parts.items()}
    feats = {fs: {p: features(w.poses, w.controls, fps, fs) for p, w in win.items()} for fs in FEATURE_SETS}
    classifiers, selection = {}, {}
    for fs in FEATURE_SETS:
        clf, table = select_classifier(feats[fs]["train"], win["train"].label, feats[fs]["val"], win["val"].label,
                                       names, opts.grid, opts.seed0, fs)
        classifiers[fs], selection[fs] = clf, table
        chosen = next(r for r in table if r["chosen"])
        log.info("classifier (%s): %s, L2 %g (validation balanced accuracy %.3f, best %.3f)", fs, clf.kind, clf.l2,
                 chosen["val_balanced_accuracy"], max(r["val_balanced_accuracy"] for r in table))
    clf = classifiers["body"]
    cm_rec = {fs: confusion_matrix(win["test"].label, classifiers[fs].predict(feats[fs]["test"]), K)
              for fs in FEATURE_SETS}
    cm_val = confusion_matrix(win["val"].label, clf.predict(feats["body"]["val"]), K)
    control = fit_classifier(feats["body"]["train"], shuffled_labels(win["train"].label, win["train"].row, opts.seed0),
                             names, clf.kind, clf.l2, opts.seed0)
    cm_shuffled = confusion_matrix(win["test"].label, control.predict(feats["body"]["test"]), K)
    return RecordedFit(classifiers, selection, cm_rec, cm_val, cm_shuffled, int(len(win["train"].label)))


def target_met(generated: float, recorded: float):
    """Generated accuracy >= ACCURACY_RATIO x recorded; None (no verdict) where either is undefined
    or the recorded accuracy is 0 (the classifier does not know the style)."""
    if not (np.isfinite(generated) and np.isfinite(recorded)) or recorded <= 0:
        return None
    return bool(generated >= ACCURACY_RATIO * recorded)


def generated_accuracy(fit: RecordedFit, rows, names, fps: float, opts, skip0: int) -> tuple[dict, dict]:
    """report.json's ``accuracy`` section for ``rows`` (``generation.TestRows``): per variant and
    feature set, overall and per style, matched (requested = the take's own style) and cross; and
    the summed confusion matrices, ``(variant, feature set) -> (K, K)``."""
    K = len(names)
    gen, own, src_seed = rows.gen, rows.own, rows.seed
    accuracy_report = {}
    cms_gen = {}
    for v in VARIANTS:
        gw = windows_of(gen.poses[v], gen.controls, rows.requested, opts.window, opts.stride, skip0)
        g_own = own[gw.row]
        g_seed = src_seed[gw.row]
        per = {}
        for fs in FEATURE_SETS:
            pred = fit.classifiers[fs].predict(features(gw.poses, gw.controls, fps, fs))
            per_seed = [confusion_matrix(gw.label[g_seed == k], pred[g_seed == k], K) for k in range(opts.seeds)]
            matched = [confusion_matrix(gw.label[(g_seed == k) & (g_own == gw.label)],
                                        pred[(g_seed == k) & (g_own == gw.label)], K) for k in range(opts.seeds)]
            cross = [confusion_matrix(gw.label[(g_seed == k) & (g_own != gw.label)],
                                      pred[(g_seed == k) & (g_own != gw.label)], K) for k in range(opts.seeds)]
            # where a cross-style request's window went: its requested style or its history's own
            crossed = [(g_seed == k) & (g_own != gw.label) for k in range(opts.seeds)]
            to_own = [float(np.mean(pred[x] == g_own[x])) if x.any() else float("nan") for x in crossed]
            total = np.sum(per_seed, axis=0)
            cms_gen[(v, fs)] = total
            cm_rec = fit.recorded[fs]
            rec_acc = accuracy(cm_rec)
            rec_rec = recalls(cm_rec)
            per_style = {}
            for j, n in enumerate(names):
                vals = [recalls(c)[j] for c in per_seed]
                mean = M.mean_std(vals)[0]
                per_style[n] = {"recorded": float(rec_rec[j]), "recorded_windows": int(cm_rec[j].sum()),
                                "generated": seed_summary(vals), "generated_windows": int(total[j].sum()),
                                "generated_matched": seed_summary([recalls(c)[j] for c in matched]),
                                "generated_cross": seed_summary([recalls(c)[j] for c in cross]),
                                "ratio": mean / rec_rec[j] if rec_rec[j] > 0 else float("nan"),
                                "target_met": target_met(mean, rec_rec[j])}
            overall = seed_summary([accuracy(c) for c in per_seed])
            per[fs] = {"recorded": rec_acc, "recorded_windows": int(cm_rec.sum()), "generated": overall,
                       "generated_windows": int(total.sum()),
                       "generated_matched": seed_summary([accuracy(c) for c in matched]),
                       "generated_cross": seed_summary([accuracy(c) for c in cross]),
                       "cross_classified_as_history_style": seed_summary(to_own),
                       "ratio": overall["mean"] / rec_acc if rec_acc > 0 else float("nan"),
                       "target_met": target_met(overall["mean"], rec_acc),
                       "per_style": per_style, "confusion_generated": total.tolist(),
                       "confusion_generated_per_seed": [c.tolist() for c in per_seed]}
        accuracy_report[v] = per
    return accuracy_report, cms_gen


def confusion_figures(fit: RecordedFit, cms_gen: dict, names, window: int, seeds: int, out: Path) -> list[str]:
    """``confusion_recorded.png`` and ``confusion_generated_{variant}.png`` (body features); their names."""
    cm = fit.recorded["body"]
    plot_confusion(cm, names, out / "confusion_recorded.png",
                   f"recorded test windows ({window} frames): accuracy {accuracy(cm):.2f}")
    figures = ["confusion_recorded.png"]
    for v in VARIANTS:
        name = f"confusion_generated_{v}.png"
        plot_confusion(cms_gen[(v, "body")], names, out / name,
                       f"generated, {VARIANT_LABELS[v]}, {seeds} seed(s): accuracy "
                       f"{accuracy(cms_gen[(v, 'body')]):.2f}")
        figures.append(name)
    return figures
