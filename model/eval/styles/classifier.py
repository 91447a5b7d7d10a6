"""The style classifier (numpy only): logistic regression or a one-hidden-layer MLP on window
features, chosen on the validation windows, and the confusion-matrix accuracies that read it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The classifier settings tried on the validation windows (kind, L2 weight), simplest first:
# logistic regression from the strongest L2 down, then the MLP. ``select_classifier`` keeps the
# first whose validation balanced accuracy is within SELECT_TOLERANCE of the best (a one-window
# gain on a few hundred validation windows does not buy a bigger model).
CLASSIFIER_GRID = (("logreg", 1e-1), ("logreg", 1e-2), ("logreg", 1e-3), ("mlp", 1e-2), ("mlp", 1e-3))
SELECT_TOLERANCE = 0.005
MLP_HIDDEN = 32
LOGREG_STEPS, LOGREG_LR = 300, 0.05  # full-batch Adam
MLP_STEPS, MLP_LR = 400, 0.01


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def _adam(params: list, grad_fn, iters: int, lr: float) -> None:
    """Full-batch Adam on ``params`` (arrays updated in place); ``grad_fn()`` -> their gradients."""
    m = [np.zeros_like(p) for p in params]
    v = [np.zeros_like(p) for p in params]
    b1, b2, eps = 0.9, 0.999, 1e-8
    for t in range(1, iters + 1):
        for p, g, mi, vi in zip(params, grad_fn(), m, v):
            mi *= b1
            mi += (1 - b1) * g
            vi *= b2
            vi += (1 - b2) * g * g
            p -= lr * (mi / (1 - b1**t)) / (np.sqrt(vi / (1 - b2**t)) + eps)


@dataclass
class StyleClassifier:
    """A fitted classifier: standardisation (training mean and std), then logistic regression
    (``kind="logreg"``) or a one-hidden-layer tanh MLP (``"mlp"``)."""

    names: tuple  # class names in label order
    kind: str
    l2: float
    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)
    params: list  # logreg: [W (D, K), b (K,)]; mlp: [W1, b1, W2, b2]
    feature_set: str = "body"

    def logits(self, X: np.ndarray) -> np.ndarray:
        Z = ((np.asarray(X, np.float64) - self.mean) / self.std).astype(np.float32)
        if self.kind == "logreg":
            W, b = self.params
            return Z @ W + b
        W1, b1, W2, b2 = self.params
        return np.tanh(Z @ W1 + b1) @ W2 + b2

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(W,) predicted class of each feature row."""
        if len(X) == 0:
            return np.zeros(0, np.int64)
        return self.logits(X).argmax(axis=1)

    def describe(self) -> dict:
        return {"kind": self.kind, "l2": self.l2, "hidden": MLP_HIDDEN if self.kind == "mlp" else None,
                "features": self.feature_set, "feature_dim": int(len(self.mean)), "classes": list(self.names)}


def fit_classifier(X: np.ndarray, y: np.ndarray, names, kind: str = "logreg", l2: float = 1e-3, seed: int = 0,
                   iters: int | None = None, feature_set: str = "body") -> StyleClassifier:
    """Fit on training features ``X`` ``(N, D)`` and labels ``y`` ``(N,)`` in ``0 .. K-1``.

    Standardised on ``X``; cross-entropy (mean over rows) + ``l2/2 * |W|^2`` by full-batch Adam
    in float32 (logreg: ``LOGREG_STEPS`` steps at ``LOGREG_LR``; mlp: ``MLP_HIDDEN`` tanh units,
    weights drawn from ``default_rng(seed)``, ``MLP_STEPS`` steps at ``MLP_LR``). Deterministic
    for a seed.
    """
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.int64)
    K = len(names)
    if len(X) == 0:
        raise ValueError("classifier: no training windows")
    mean, std = X.mean(0), X.std(0)
    std = np.where(std < 1e-6, 1.0, std)
    Z = ((X - mean) / std).astype(np.float32)
    Y = np.eye(K, dtype=np.float32)[y]
    N, D = Z.shape
    l2_value, l2 = float(l2), np.float32(l2)
    if kind == "logreg":
        W, b = np.zeros((D, K), np.float32), np.zeros(K, np.float32)

        def grads():
            G = (_softmax(Z @ W + b) - Y) / N
            return [Z.T @ G + l2 * W, G.sum(0)]

        _adam([W, b], grads, iters or LOGREG_STEPS, LOGREG_LR)
        params = [W, b]
    elif kind == "mlp":
        rng = np.random.default_rng(seed)
        W1 = (rng.standard_normal((D, MLP_HIDDEN)) / np.sqrt(D)).astype(np.float32)
        b1 = np.zeros(MLP_HIDDEN, np.float32)
        W2 = (rng.standard_normal((MLP_HIDDEN, K)) / np.sqrt(MLP_HIDDEN)).astype(np.float32)
        b2 = np.zeros(K, np.float32)

        def grads():
            H = np.tanh(Z @ W1 + b1)
            G = (_softmax(H @ W2 + b2) - Y) / N
            GH = (G @ W2.T) * (1 - H * H)
            return [Z.T @ GH + l2 * W1, GH.sum(0), H.T @ G + l2 * W2, G.sum(0)]

        _adam([W1, b1, W2, b2], grads, iters or MLP_STEPS, MLP_LR)
        params = [W1, b1, W2, b2]
    else:
        raise ValueError(f"classifier kind: expected logreg or mlp, got {kind!r}")
    return StyleClassifier(tuple(names), kind, l2_value, mean, std, params, feature_set)


def confusion_matrix(y_true, y_pred, k: int) -> np.ndarray:
    """``(k, k)`` counts: row = true class, column = predicted class."""
    cm = np.zeros((k, k), np.int64)
    np.add.at(cm, (np.asarray(y_true, np.int64), np.asarray(y_pred, np.int64)), 1)
    return cm


def accuracy(cm: np.ndarray) -> float:
    """Fraction of all windows classified right; NaN without windows."""
    n = cm.sum()
    return float(np.trace(cm) / n) if n else float("nan")


def recalls(cm: np.ndarray) -> np.ndarray:
    """``(k,)`` accuracy per true class (NaN for a class without windows)."""
    n = cm.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.diag(cm) / np.maximum(n, 1), np.nan)


def balanced_accuracy(cm: np.ndarray) -> float:
    """Mean of the per-class accuracies over the classes that have windows."""
    r = recalls(cm)
    return float(np.nanmean(r)) if np.isfinite(r).any() else float("nan")


def select_classifier(X_train, y_train, X_val, y_val, names, grid=CLASSIFIER_GRID, seed: int = 0,
                      feature_set: str = "body",
                      tolerance: float = SELECT_TOLERANCE) -> tuple[StyleClassifier, list[dict]]:
    """Fit every (kind, L2) of ``grid`` (simplest first) on the training windows and keep the first
    whose balanced accuracy on the validation windows is within ``tolerance`` of the best one.
    Returns the chosen classifier (fitted on the training windows only) and the validation table."""
    fitted, table = [], []
    for kind, l2 in grid:
        clf = fit_classifier(X_train, y_train, names, kind, l2, seed, feature_set=feature_set)
        cm = confusion_matrix(y_val, clf.predict(X_val), len(names))
        table.append({"kind": kind, "l2": l2, "val_accuracy": accuracy(cm),
                      "val_balanced_accuracy": balanced_accuracy(cm), "chosen": False})
        fitted.append(clf)
    scores = np.array([r["val_balanced_accuracy"] for r in table], np.float64)
    scores = np.where(np.isfinite(scores), scores, -1.0)
    pick = int(np.argmax(scores >= scores.max() - tolerance))
    table[pick]["chosen"] = True
    return fitted[pick], table


def shuffled_labels(labels: np.ndarray, rows: np.ndarray, seed: int = 0) -> np.ndarray:
    """The shuffled-label control: the takes' labels permuted among the takes (one label per take:
    ``labels`` per window, ``rows`` the take of each window), so a window keeps its take's shuffled label."""
    rows = np.asarray(rows)
    takes = np.unique(rows)
    take_label = np.array([labels[rows == t][0] for t in takes])
    perm = np.random.default_rng(seed).permutation(len(takes))
    mapping = dict(zip(takes.tolist(), take_label[perm].tolist()))
    return np.array([mapping[r] for r in rows.tolist()], np.int64)
