"""What each code means physically: the end-effector motion over the next w frames, per code (numpy).

For every frame t the motion is taken from the end-effector pose at t to the pose at t + h
(h = horizon; clamped to the episode's last frame, like the window dataset's edge repeat):
- translation d = p(t+h) - p(t), world frame, metres;
- rotation: the relative rotation R(t+h) R(t)^T (world frame) as a rotation vector (axis * angle);
- gripper change g(t+h) - g(t) (1 open, 0 closed: -1 closes, +1 opens).

Consistency score of a code = the mean cosine similarity over all distinct pairs (i, j), i != j,
of the unit translation directions u = d / |d| of the code's frames:
    C = (|sum_i u_i|^2 - n) / (n (n - 1)).
Frames that move less than `min_distance` (direction undefined) are left out; a code needs two
directions for a score. The pairwise mean is unbiased: for directions drawn independently from
an isotropic distribution its expectation is exactly 0 (the mean cosine to the code's own mean
direction would be positive, about 1/sqrt(n)). With several arms the score is the mean over arms.
The random baseline is the same score after a seeded permutation of the code labels across frames
(same code frequencies, no relation to the motion), averaged over a few permutations.
A summary over codes weighs each code's score by its number of directions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geomola.geometry.rotations import quat_canonical, quat_conjugate_xyzw, quat_multiply_xyzw, quat_normalize

MIN_DISTANCE = 0.002  # m: below this a frame's translation direction is undefined
STILL_DISTANCE = 0.005  # m: a mean translation below this is described as no translation
STILL_ANGLE_DEG = 5.0  # rotations below this are not described


@dataclass
class FrameMotion:
    """Per-frame end-effector motion over the horizon: arrays with a leading frame axis N and an arm axis A."""

    translation: np.ndarray  # (N, A, 3) metres
    rotvec: np.ndarray  # (N, A, 3) radians, world-frame axis * angle
    gripper_change: np.ndarray  # (N, A)
    complete: np.ndarray  # (N,) bool: t + h lies inside the episode (no clamping)

    def select(self, mask: np.ndarray) -> FrameMotion:
        """The frames where `mask` (N,) is True (or the given indices)."""
        return FrameMotion(self.translation[mask], self.rotvec[mask], self.gripper_change[mask], self.complete[mask])

    @staticmethod
    def concatenate(parts: Sequence[FrameMotion]) -> FrameMotion:
        """Frames of several episodes, in order."""
        return FrameMotion(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("translation", "rotvec", "gripper_change", "complete")
            )
        )


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) (axis * angle, angle in [0, pi]) of xyzw quaternions (..., 4)."""
    q = quat_canonical(quat_normalize(np.asarray(q, np.float64)))
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    return np.where(s > 1e-12, q[..., :3] / np.maximum(s, 1e-12) * angle, 0.0)


def episode_motion(ee_pose: np.ndarray, gripper: np.ndarray, horizon: int) -> FrameMotion:
    """Motion from each frame t to t + horizon (clamped) of one episode: ee_pose (L, A, 7) xyz+xyzw, gripper (L, A)."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    t = np.arange(len(ee_pose))
    return motion_to(ee_pose, gripper, np.minimum(t + horizon, len(ee_pose) - 1), t + horizon < len(ee_pose))


def motion_to(ee_pose: np.ndarray, gripper: np.ndarray, ends: np.ndarray, complete: np.ndarray) -> FrameMotion:
    """Motion from each frame t to frame ends[t] of one episode (ee_pose (L, A, 7), gripper (L, A));
    `complete` (L,) marks the frames whose end is a real frame, not an edge repeat."""
    ee_pose = np.asarray(ee_pose, np.float64)
    gripper = np.asarray(gripper, np.float64)
    if ee_pose.ndim == 2:
        ee_pose = ee_pose[:, None]
    if gripper.ndim == 1:
        gripper = gripper[:, None]
    if ee_pose.ndim != 3 or ee_pose.shape[-1] != 7 or gripper.shape != ee_pose.shape[:2]:
        raise ValueError(f"ee_pose must be (L, A, 7) and gripper (L, A); got {ee_pose.shape} and {gripper.shape}")
    t = np.arange(ee_pose.shape[0])
    t2 = np.asarray(ends, np.int64)
    if t2.shape != t.shape:
        raise ValueError(f"ends must be one frame index per frame ({t.shape}), got {t2.shape}")
    q_rel = quat_multiply_xyzw(ee_pose[t2, :, 3:], quat_conjugate_xyzw(ee_pose[t, :, 3:]))
    return FrameMotion(
        translation=ee_pose[t2, :, :3] - ee_pose[t, :, :3],
        rotvec=quat_to_rotvec(q_rel),
        gripper_change=gripper[t2] - gripper[t],
        complete=np.asarray(complete, bool),
    )


def pairwise_consistency(translation: np.ndarray, min_distance: float = MIN_DISTANCE) -> tuple[float, int]:
    """Mean pairwise cosine of the translation directions (n, A, 3) (mean over arms) and the direction count.

    NaN when fewer than two frames move at least `min_distance` (for every arm that counts).
    """
    t = np.asarray(translation, np.float64)
    if t.ndim == 2:
        t = t[:, None]
    scores, used = [], 0
    for a in range(t.shape[1]):
        d = t[:, a]
        norm = np.linalg.norm(d, axis=-1)
        u = d[norm >= min_distance] / norm[norm >= min_distance, None]
        n = len(u)
        used = max(used, n)
        if n >= 2:
            s = u.sum(0)
            scores.append((float(s @ s) - n) / (n * (n - 1)))
    return (float(np.mean(scores)) if scores else float("nan")), used


def label_consistency(
    translation: np.ndarray, labels: np.ndarray, min_distance: float = MIN_DISTANCE
) -> tuple[dict[int, float], dict[int, int], float]:
    """Per label: consistency score and direction count; and their direction-weighted mean over labels."""
    labels = np.asarray(labels).ravel()
    scores, counts = {}, {}
    for lab in np.unique(labels):
        scores[int(lab)], counts[int(lab)] = pairwise_consistency(translation[labels == lab], min_distance)
    ok = [k for k in scores if scores[k] == scores[k]]
    weights = np.array([counts[k] for k in ok], np.float64)
    overall = float(np.average([scores[k] for k in ok], weights=weights)) if ok and weights.sum() else float("nan")
    return scores, counts, overall


def random_consistency(
    translation: np.ndarray,
    labels: np.ndarray,
    permutations: int = 5,
    seed: int = 0,
    min_distance: float = MIN_DISTANCE,
) -> tuple[dict[int, float], float]:
    """The same scores for seeded random permutations of the labels (same frequencies), averaged."""
    rng = np.random.default_rng(seed)
    labels = np.asarray(labels).ravel()
    per: dict[int, list[float]] = {}
    overall = []
    for _ in range(permutations):
        perm = rng.permutation(labels)
        scores, _, o = label_consistency(translation, perm, min_distance)
        overall.append(o)
        for k, v in scores.items():
            per.setdefault(k, []).append(v)
    mean = {k: (float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")) for k, v in per.items()}
    finite = [o for o in overall if o == o]
    return mean, (float(np.mean(finite)) if finite else float("nan"))


def _axis_name(axis: np.ndarray) -> str:
    """'+z' when the axis is within ~35 degrees of a world axis, else the rounded vector."""
    k = int(np.argmax(np.abs(axis)))
    if abs(axis[k]) >= 0.82:
        return f"{'+' if axis[k] > 0 else '-'}{'xyz'[k]}"
    return "(" + ", ".join(f"{v:+.2f}" for v in axis) + ")"


def describe_arm(
    translation: np.ndarray, rot_angle_deg: float, rot_axis: np.ndarray, frac_close: float, frac_open: float
) -> str:
    """One phrase for one arm's mean motion, world axes with +z up: e.g. 'down 3.1 cm, gripper closes'."""
    parts = []
    d = np.asarray(translation, np.float64)
    mags = np.abs(d)
    if np.linalg.norm(d) >= STILL_DISTANCE:
        for k in np.argsort(-mags):
            if mags[k] < max(STILL_DISTANCE / 2, 0.4 * mags.max()):
                break
            name = ("up" if d[k] > 0 else "down") if k == 2 else f"{'+' if d[k] > 0 else '-'}{'xyz'[k]}"
            parts.append(f"{name} {100 * mags[k]:.1f} cm")
    if rot_angle_deg >= STILL_ANGLE_DEG:
        parts.append(f"rotates {rot_angle_deg:.0f} deg about {_axis_name(np.asarray(rot_axis))}")
    if frac_close > 0.5:
        parts.append("gripper closes")
    elif frac_open > 0.5:
        parts.append("gripper opens")
    return ", ".join(parts) if parts else "still"


@dataclass
class CodeMotion:
    """Mean end-effector motion of the frames of one code (or code tuple); per-arm lists."""

    codes: list[int]  # [code] for a position, the tuple for a tuple
    count: int
    translation_mean: list[list[float]]  # (A, 3) m
    translation_std: list[list[float]]  # (A, 3) m, per axis
    distance_mean: list[float]  # (A,) mean |d| m
    rotation_angle_deg: list[float]  # (A,) angle of the mean rotation vector
    rotation_axis: list[list[float]]  # (A, 3) unit axis of the mean rotation vector
    rotation_abs_deg: list[float]  # (A,) mean per-frame rotation angle
    gripper_change: list[float]  # (A,) mean
    gripper_close_fraction: list[float]
    gripper_open_fraction: list[float]
    consistency: float
    consistency_random: float
    directions: int
    description: str


def summarize_motion(
    motion: FrameMotion,
    codes: list[int],
    consistency: float = float("nan"),
    consistency_random: float = float("nan"),
    directions: int = 0,
) -> CodeMotion:
    """Statistics and one-line description of a set of frames' motions."""
    tr, rv, gc = motion.translation, motion.rotvec, motion.gripper_change
    mean_rv = rv.mean(0)
    angle = np.linalg.norm(mean_rv, axis=-1)
    axis = np.where(angle[:, None] > 1e-12, mean_rv / np.maximum(angle[:, None], 1e-12), [1.0, 0.0, 0.0])
    close, opened = (gc < -0.5).mean(0), (gc > 0.5).mean(0)
    mean_t = tr.mean(0)
    phrases = [
        describe_arm(mean_t[a], float(np.degrees(angle[a])), axis[a], float(close[a]), float(opened[a]))
        for a in range(tr.shape[1])
    ]
    desc = phrases[0] if len(phrases) == 1 else "; ".join(f"arm {a}: {p}" for a, p in enumerate(phrases))
    return CodeMotion(
        codes=[int(c) for c in codes],
        count=int(len(tr)),
        translation_mean=mean_t.tolist(),
        translation_std=tr.std(0).tolist(),
        distance_mean=np.linalg.norm(tr, axis=-1).mean(0).tolist(),
        rotation_angle_deg=np.degrees(angle).tolist(),
        rotation_axis=axis.tolist(),
        rotation_abs_deg=np.degrees(np.linalg.norm(rv, axis=-1)).mean(0).tolist(),
        gripper_change=gc.mean(0).tolist(),
        gripper_close_fraction=close.tolist(),
        gripper_open_fraction=opened.tolist(),
        consistency=consistency,
        consistency_random=consistency_random,
        directions=directions,
        description=desc,
    )


@dataclass
class LabelingMotion:
    """Code-to-motion table of one labeling (a code position, or the top tuples)."""

    labeling: str
    codes: list[CodeMotion]
    consistency: float  # direction-weighted mean over codes
    consistency_random: float


def labeling_motion(
    motion: FrameMotion,
    labels: np.ndarray,
    label_codes: dict[int, list[int]],
    name: str,
    min_count: int = 1,
    permutations: int = 5,
    seed: int = 0,
    min_distance: float = MIN_DISTANCE,
) -> LabelingMotion:
    """Motion per label (frames labelled `labels` (N,)), with consistency beside the random baseline.

    `label_codes` maps each label to report to its codes ([code] or a tuple); the consistency
    summary uses all labels (so the baseline permutes all frames), the table only those listed
    with at least `min_count` frames, most frequent first.
    """
    labels = np.asarray(labels).ravel()
    if len(labels) != len(motion.translation):
        raise ValueError(f"{len(labels)} labels for {len(motion.translation)} frames")
    scores, counts, overall = label_consistency(motion.translation, labels, min_distance)
    rand, rand_overall = random_consistency(motion.translation, labels, permutations, seed, min_distance)
    rows = []
    for lab, codes in label_codes.items():
        mask = labels == lab
        if mask.sum() >= max(min_count, 1):
            rows.append(
                summarize_motion(
                    motion.select(mask),
                    codes,
                    scores.get(lab, float("nan")),
                    rand.get(lab, float("nan")),
                    counts.get(lab, 0),
                )
            )
    rows.sort(key=lambda r: (-r.count, r.codes))
    return LabelingMotion(name, rows, overall, rand_overall)
