"""Codebook statistics of code assignments (pure numpy): usage, perplexity, tuples, task information.

Conventions
-----------
- `codes` is an int array (N, n_s): for each of N frames, the code index chosen at each of the
  n_s positions. `num_codes` is the codebook size K.
- Entropies are in nats; perplexity = exp(entropy) of the empirical code distribution, so a
  uniform use of all K codes gives K and a single code gives 1.
- Normalised mutual information uses the arithmetic mean of the two entropies (sklearn's default
  `average_method="arithmetic"`): NMI(a, b) = I(a; b) / ((H(a) + H(b)) / 2), with NMI = 1 when
  both labelings are constant (identical trivial labelings) and 0 when only one is. The plug-in
  estimate of I is biased upwards by about (|a| - 1)(|b| - 1) / (2N) nats for independent labels,
  so every NMI is reported beside `nmi_chance`: the mean NMI after seeded random permutations of
  the task labels (same label frequencies, no association). A code carries task identity only
  where NMI clearly exceeds its chance level.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geomola.models.nsvq import perplexity


def _check_codes(codes: np.ndarray, num_codes: int | None = None) -> np.ndarray:
    """Validate an (N, n_s) integer code array (values in [0, num_codes) when given)."""
    codes = np.asarray(codes)
    if codes.ndim != 2 or not np.issubdtype(codes.dtype, np.integer):
        raise ValueError(f"codes must be an integer array (N, n_s), got {codes.dtype} {codes.shape}")
    if num_codes is not None and codes.size and (codes.min() < 0 or codes.max() >= num_codes):
        raise ValueError(f"code indices must lie in [0, {num_codes}), got {codes.min()}..{codes.max()}")
    return codes


def usage_counts(codes: np.ndarray, num_codes: int) -> np.ndarray:
    """Histogram (n_s, K) of how many frames chose each code at each position."""
    codes = _check_codes(codes, num_codes)
    return np.stack([np.bincount(codes[:, j], minlength=num_codes) for j in range(codes.shape[1])])


def entropy(counts: np.ndarray) -> float:
    """Shannon entropy (nats) of the distribution given by non-negative `counts`."""
    counts = np.asarray(counts, np.float64).ravel()
    total = counts.sum()
    if total <= 0:
        return 0.0
    p = counts[counts > 0] / total
    return float(-(p * np.log(p)).sum())


def utilisation(counts: np.ndarray) -> float:
    """Fraction of the codebook used at least once in a histogram (K,)."""
    counts = np.asarray(counts).ravel()
    return float((counts > 0).sum() / counts.size)


def dead_codes(counts: np.ndarray) -> list[int]:
    """Indices of the codes a histogram (K,) never saw."""
    return [int(i) for i in np.flatnonzero(np.asarray(counts).ravel() == 0)]


def tuple_labels(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distinct code tuples (U, n_s), each frame's tuple label (N,), and tuple counts (U,), most frequent first."""
    codes = _check_codes(codes)
    uniq, inverse, counts = np.unique(codes, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    order = np.lexsort((np.arange(len(counts)), -counts))  # by count, ties by tuple order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return uniq[order], rank[inverse], counts[order]


def label_ids(labels: Sequence) -> tuple[list, np.ndarray]:
    """Sorted distinct values of `labels` and the integer id (N,) of each."""
    uniq, ids = np.unique(np.asarray(labels), return_inverse=True)
    return uniq.tolist(), ids.reshape(-1)


def contingency(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Joint count table (|a|, |b|) of two integer labelings of the same N items."""
    a, b = np.asarray(a).ravel(), np.asarray(b).ravel()
    if a.shape != b.shape:
        raise ValueError(f"labelings differ in length: {a.shape[0]} vs {b.shape[0]}")
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ai.max() + 1 if ai.size else 0, bi.max() + 1 if bi.size else 0), np.int64)
    np.add.at(table, (ai, bi), 1)
    return table


def mutual_information(a: np.ndarray, b: np.ndarray) -> float:
    """Plug-in mutual information I(a; b) in nats of two labelings."""
    table = contingency(a, b).astype(np.float64)
    n = table.sum()
    if n == 0:
        return 0.0
    pa, pb = table.sum(1) / n, table.sum(0) / n
    nz = table > 0
    pab = table[nz] / n
    outer = np.outer(pa, pb)[nz]
    return float(max(0.0, (pab * np.log(pab / outer)).sum()))


def normalized_mutual_information(a: np.ndarray, b: np.ndarray) -> float:
    """NMI = I / mean(H(a), H(b)) in [0, 1] (arithmetic normalisation); 1 for identical labelings."""
    table = contingency(a, b)
    ha, hb = entropy(table.sum(1)), entropy(table.sum(0))
    if ha == 0.0 and hb == 0.0:
        return 1.0
    if ha == 0.0 or hb == 0.0:
        return 0.0
    return float(min(1.0, mutual_information(a, b) / (0.5 * (ha + hb))))


def chance_nmi(a: np.ndarray, b: np.ndarray, permutations: int = 5, seed: int = 0) -> float:
    """Mean NMI of `a` against seeded permutations of `b`: the plug-in estimator's level for no association."""
    rng = np.random.default_rng(seed)
    b = np.asarray(b).ravel()
    return float(np.mean([normalized_mutual_information(a, rng.permutation(b)) for _ in range(permutations)]))


@dataclass
class PositionStats:
    """Usage of one code position."""

    position: int
    counts: list[int]
    perplexity: float
    utilisation: float
    dead_codes: list[int]


@dataclass
class TupleStats:
    """One code tuple, how many frames chose it, and the cumulative coverage of the top tuples up to it."""

    codes: list[int]
    count: int
    fraction: float
    cumulative: float


@dataclass
class TaskInformation:
    """NMI between a code labeling (one position, or whole tuples) and the task, beside its chance level."""

    labeling: str  # "position 0", ..., or "tuple"
    nmi: float
    nmi_chance: float
    mutual_information: float


@dataclass
class CodebookStats:
    """Everything the codebook report says about a set of assignments."""

    num_frames: int
    num_codes: int
    positions: list[PositionStats]
    distinct_tuples: int
    top_tuples: list[TupleStats]
    tasks: list[str]
    task_counts: dict[str, list[list[int]]]  # task -> (n_s, K) histogram
    task_information: list[TaskInformation]


def position_stats(codes: np.ndarray, num_codes: int) -> list[PositionStats]:
    """Histogram, perplexity, utilisation and dead codes of each position."""
    out = []
    for j, c in enumerate(usage_counts(codes, num_codes)):
        out.append(PositionStats(j, [int(x) for x in c], perplexity(c), utilisation(c), dead_codes(c)))
    return out


def top_tuples(codes: np.ndarray, k: int = 10) -> tuple[int, list[TupleStats]]:
    """Number of distinct tuples and the k most frequent with their share and cumulative coverage of frames."""
    uniq, _, counts = tuple_labels(codes)
    n = max(int(counts.sum()), 1)
    cum = np.cumsum(counts[:k]) / n
    return len(uniq), [
        TupleStats([int(x) for x in uniq[i]], int(counts[i]), float(counts[i] / n), float(cum[i]))
        for i in range(min(k, len(uniq)))
    ]


def task_histograms(codes: np.ndarray, tasks: Sequence[str], num_codes: int) -> dict[str, np.ndarray]:
    """Per task, the (n_s, K) histogram of its frames' codes."""
    codes = _check_codes(codes, num_codes)
    names, ids = label_ids(tasks)
    if len(ids) != len(codes):
        raise ValueError(f"{len(ids)} task labels for {len(codes)} frames")
    return {str(t): usage_counts(codes[ids == i], num_codes) for i, t in enumerate(names)}


def task_information(
    codes: np.ndarray, tasks: Sequence[str], permutations: int = 5, seed: int = 0
) -> list[TaskInformation]:
    """NMI (and chance level, MI) between the task and each position's code, and the whole tuple.

    With a single task the NMI is undefined and reported as NaN (null in the JSON report).
    """
    codes = _check_codes(codes)
    _, task_ids = label_ids(tasks)
    _, tuple_ids, _ = tuple_labels(codes)
    labelings = [(f"position {j}", codes[:, j]) for j in range(codes.shape[1])] + [("tuple", tuple_ids)]
    if task_ids.size and task_ids.max() == 0:  # one task: there is no task identity to carry
        return [TaskInformation(name, float("nan"), float("nan"), 0.0) for name, _ in labelings]
    return [
        TaskInformation(
            name,
            normalized_mutual_information(lab, task_ids),
            chance_nmi(lab, task_ids, permutations, seed),
            mutual_information(lab, task_ids),
        )
        for name, lab in labelings
    ]


def codebook_stats(
    codes: np.ndarray, tasks: Sequence[str], num_codes: int, top_k: int = 10, permutations: int = 5, seed: int = 0
) -> CodebookStats:
    """All codebook statistics of assignments `codes` (N, n_s) with one task label per frame."""
    codes = _check_codes(codes, num_codes)
    if len(codes) == 0:
        raise ValueError("no frames to compute codebook statistics on")
    distinct, top = top_tuples(codes, top_k)
    hists = task_histograms(codes, tasks, num_codes)
    return CodebookStats(
        num_frames=len(codes),
        num_codes=num_codes,
        positions=position_stats(codes, num_codes),
        distinct_tuples=distinct,
        top_tuples=top,
        tasks=list(hists),
        task_counts={t: h.tolist() for t, h in hists.items()},
        task_information=task_information(codes, tasks, permutations, seed),
    )
