"""Linear probes of what an input knows about the next keypose, cross-validated by episode (pure numpy).

For N samples with an episode id each, a feature matrix X (N, D) predicts
- the displacement Y (N, A, 3) of every arm's end effector to the next keypose (ridge regression), and
- the gripper change per arm, a class in GRIPPER_CLASSES (a least-squares linear classifier: ridge
  on the one-hot classes, argmax).
Features are standardised with the training fold's mean and std (constant columns drop out,
NaN entries take the training mean). The ridge strength is chosen per outer fold by an inner
cross-validation over the training episodes (fixed at DEFAULT_LAMBDA with one training episode).
Folds split the episodes, so no episode is both trained on and tested; the scores pool every
sample's held-out prediction:
- displacement error: median and mean over samples and arms of |y - y_hat| in cm (the median
  follows the typical sample, often an arm that barely moves; the mean and R^2 the large moves);
- R^2 = 1 - sum |y - y_hat|^2 / sum |y - mean(y)|^2 (all arms and axes together; the mean over
  all samples, so predicting each training fold's mean, the chance input, scores about 0 or below);
- gripper accuracy, and balanced accuracy (per arm the mean recall over the classes present; a
  majority-class guess scores 1 / classes present).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

GRIPPER_CLASSES = ("none", "close", "open")  # open->close is "close", close->open is "open"
LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)
DEFAULT_LAMBDA = 10.0
MAX_FOLDS = 5


def gripper_change_classes(now: np.ndarray, target: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Class index (N, A) of the gripper change from `now` to `target` (1 open, 0 closed): 0 none, 1 close, 2 open."""
    a, b = np.asarray(now) > threshold, np.asarray(target) > threshold
    return np.where(a & ~b, 1, np.where(~a & b, 2, 0)).astype(np.int64)


def episode_folds(episodes: np.ndarray, k: int | None = None, seed: int = 0) -> list[np.ndarray]:
    """Held-out sample masks of k = min(MAX_FOLDS, episodes) folds; each episode lies in exactly one fold.

    Episodes are shuffled (seeded) and dealt into k groups of near-equal episode count.
    """
    episodes = np.asarray(episodes).ravel()
    uniq = np.unique(episodes)
    k = min(MAX_FOLDS, len(uniq)) if k is None else min(int(k), len(uniq))
    if k < 2:
        raise ValueError(f"episode folds need at least 2 episodes, got {len(uniq)}")
    order = np.random.default_rng(seed).permutation(uniq)
    return [np.isin(episodes, group) for group in np.array_split(order, k)]


@dataclass
class Standardizer:
    """Column mean and scale of a training fold: constant columns get scale 0 (they drop out)."""

    mean: np.ndarray
    scale: np.ndarray

    @staticmethod
    def fit(x: np.ndarray) -> Standardizer:
        """Statistics of the finite entries of each column of `x` (N, D)."""
        finite = np.isfinite(x)
        count = finite.sum(0)
        filled = np.where(finite, x, 0.0)
        mean = np.divide(filled.sum(0), count, out=np.zeros(x.shape[1]), where=count > 0)
        var = np.divide((np.where(finite, x - mean, 0.0) ** 2).sum(0), count, out=np.zeros(x.shape[1]), where=count > 0)
        std = np.sqrt(var)
        return Standardizer(mean, np.divide(1.0, std, out=np.zeros_like(std), where=std > 1e-12))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Standardised copy of `x`; NaN entries become 0 (the training mean)."""
        z = (x - self.mean) * self.scale
        return np.where(np.isfinite(z), z, 0.0)


def ridge_path(x: np.ndarray, y: np.ndarray, lambdas: tuple[float, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ridge fits (weights (D, M), intercept (M,)) of y (N, M) on standardised x (N, D), one per lambda.

    Closed form through one SVD of the centred x; the intercept (the training mean of y) is not penalised.
    """
    y_mean = y.mean(0)
    xc = x - x.mean(0)
    try:
        u, s, vt = np.linalg.svd(xc, full_matrices=False)
        uty = u.T @ (y - y_mean)
    except np.linalg.LinAlgError:  # LAPACK's divide-and-conquer SVD fails to converge on some degenerate x
        s, vt, uty = _svd_by_eigh(xc, y - y_mean)
    fits = []
    for lam in lambdas:
        w = vt.T @ ((s / (s**2 + lam))[:, None] * uty)
        fits.append((w, y_mean - x.mean(0) @ w))
    return fits


def _svd_by_eigh(xc: np.ndarray, yc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Singular values s, right vectors vt and U^T yc of xc from the eigendecomposition of xc^T xc (it
    converges where the SVD may not; less exact for tiny singular values, so directions of no variance
    are dropped, as the ridge shrinks them to nothing anyway)."""
    e, v = np.linalg.eigh(xc.T @ xc)
    keep = e > max(float(e.max(initial=0.0)), 1e-300) * 1e-12  # eigh's error is about 1e-16 of the largest
    s, vt = np.sqrt(e[keep]), v[:, keep].T
    return s, vt, (vt @ (xc.T @ yc)) / s[:, None]


def _fit_predict(
    x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, lambdas: tuple[float, ...]
) -> np.ndarray:
    """Predictions (L, n_test, M) on x_test of a ridge fit per lambda (features standardised on the training rows)."""
    std = Standardizer.fit(x_train)
    xs = std(x_test)
    return np.stack([xs @ w + b for w, b in ridge_path(std(x_train), y_train, lambdas)])


def _block_sse(pred: np.ndarray, y: np.ndarray, blocks: list[slice]) -> np.ndarray:
    """Squared error (L, blocks) of predictions per lambda (L, n, M), summed within each column block."""
    sq = ((pred - y) ** 2).sum(1)  # (L, M)
    return np.stack([sq[:, b].sum(1) for b in blocks], axis=1)


def choose_lambdas(
    x: np.ndarray,
    y: np.ndarray,
    blocks: list[slice],
    episodes: np.ndarray,
    lambdas: tuple[float, ...] = LAMBDAS,
    seed: int = 0,
) -> list[float]:
    """Per column block of y, the lambda of least held-out squared error in an inner episode
    cross-validation (DEFAULT_LAMBDA when the rows hold a single episode)."""
    if len(np.unique(episodes)) < 2:
        return [DEFAULT_LAMBDA] * len(blocks)
    sse = np.zeros((len(lambdas), len(blocks)))
    for test in episode_folds(episodes, seed=seed + 1):
        sse += _block_sse(_fit_predict(x[~test], y[~test], x[test], lambdas), y[test], blocks)
    return [float(lambdas[i]) for i in sse.argmin(0)]


def cross_validated(
    x: np.ndarray, y: np.ndarray, blocks: list[slice], folds: list[np.ndarray], episodes: np.ndarray, seed: int = 0
) -> tuple[np.ndarray, list[list[float]]]:
    """Held-out ridge predictions (N, M) of y from x over the outer folds, each column block of y with
    its own lambda (chosen on the training episodes), and the chosen lambdas per fold.

    An input with no columns (D = 0) predicts each training fold's mean: the chance level.
    """
    pred = np.zeros_like(y, dtype=np.float64)
    chosen = []
    for test in folds:
        train = ~test
        if x.shape[1] == 0:
            pred[test] = y[train].mean(0)
            continue
        lams = choose_lambdas(x[train], y[train], blocks, episodes[train], seed=seed)
        chosen.append(lams)
        uniq = sorted(set(lams))
        fits = _fit_predict(x[train], y[train], x[test], tuple(uniq))
        out = np.empty((int(test.sum()), y.shape[1]))
        for b, lam in zip(blocks, lams):
            out[:, b] = fits[uniq.index(lam)][:, b]
        pred[test] = out
    return pred, chosen


@dataclass
class ProbeScore:
    """Held-out scores of one input."""

    input: str
    features: int
    displacement_median_cm: float
    displacement_mean_cm: float
    displacement_r2: float
    gripper_accuracy: float
    gripper_balanced_accuracy: float
    lambdas: list[float]  # ridge strength chosen for the displacement, per fold; empty for chance


def displacement_scores(y: np.ndarray, pred: np.ndarray) -> tuple[float, float, float]:
    """Median and mean per-arm error (cm) and pooled R^2 of displacements y, pred (N, A, 3)."""
    err = np.linalg.norm(y - pred, axis=-1)
    sst = float(((y - y.mean(0)) ** 2).sum())
    r2 = 1.0 - float(((y - pred) ** 2).sum()) / sst if sst > 0 else float("nan")
    return float(100.0 * np.median(err)), float(100.0 * err.mean()), r2


def class_scores(labels: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    """Accuracy over all (sample, arm) pairs, and balanced accuracy: per arm the mean recall over the
    classes present, averaged over arms; labels, pred (N, A) class indices."""
    labels, pred = np.asarray(labels).reshape(len(labels), -1), np.asarray(pred).reshape(len(labels), -1)
    balanced = [np.mean([(p[t == c] == c).mean() for c in np.unique(t)]) for t, p in zip(labels.T, pred.T)]
    return float((labels == pred).mean()), float(np.mean(balanced))


def probe(
    inputs: Mapping[str, np.ndarray],
    displacement: np.ndarray,
    gripper: np.ndarray,
    episodes: np.ndarray,
    seed: int = 0,
) -> tuple[list[ProbeScore], int]:
    """Score every input (name -> features (N, D)) and the chance level on the same episode folds.

    displacement (N, A, 3) metres; gripper (N, A) class indices of GRIPPER_CLASSES; episodes (N,).
    Returns the scores (the inputs in order, then "chance") and the number of folds.
    """
    y = np.asarray(displacement, np.float64)
    n, arms = y.shape[:2]
    gripper = np.asarray(gripper, np.int64)
    episodes = np.asarray(episodes).ravel()
    if gripper.shape != (n, arms) or episodes.shape != (n,):
        raise ValueError(f"expected gripper ({n}, {arms}) and episodes ({n},), got {gripper.shape}, {episodes.shape}")
    folds = episode_folds(episodes, seed=seed)
    onehot = np.eye(len(GRIPPER_CLASSES))[gripper].reshape(n, -1)  # (N, A * C)
    target = np.concatenate([y.reshape(n, -1), onehot], axis=1)
    blocks = [slice(0, 3 * arms), slice(3 * arms, target.shape[1])]
    scores = []
    for name, x in [*inputs.items(), ("chance", np.zeros((n, 0)))]:
        x = np.asarray(x, np.float64).reshape(n, -1)
        pred, lams = cross_validated(x, target, blocks, folds, episodes, seed)
        # chance: the training mean one-hot, whose argmax is the training majority class
        grip_class = pred[:, blocks[1]].reshape(n, arms, -1).argmax(-1)
        med, mean, r2 = displacement_scores(y, pred[:, blocks[0]].reshape(y.shape))
        acc, bal = class_scores(gripper, grip_class)
        scores.append(ProbeScore(name, x.shape[1], med, mean, r2, acc, bal, [lam[0] for lam in lams]))
    return scores, len(folds)
