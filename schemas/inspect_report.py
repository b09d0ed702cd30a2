"""Typed model of the JSON report `geomola inspect-codes --json FILE` writes.

Floats that have no value (a consistency score of a code with fewer than two moving frames)
are null. Lengths in metres, angles in degrees, world axes of the dataset (+z up).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

INSPECT_REPORT_VERSION = "1.1"


class _Strict(BaseModel):
    """Refuses unknown keys."""

    model_config = ConfigDict(extra="forbid")


class DatasetRef(_Strict):
    """Which dataset the codes were computed on."""

    path: str
    manifest_sha256: str
    source: str
    num_episodes: int = Field(ge=0)


class RunRef(_Strict):
    """Which pretraining run and checkpoint encoded the frames."""

    path: str
    checkpoint_step: int = Field(ge=0)
    num_codes: int = Field(gt=0, description="codebook size K")
    positions: int = Field(gt=0, description="n_s code positions per frame")
    window: int = Field(gt=0, description="w: future frames the model predicts")
    assignments: str = Field(description="cached per-frame code file in the run folder")


class PositionUsage(_Strict):
    """Usage of one code position."""

    position: int = Field(ge=0)
    counts: list[int] = Field(description="frames per code, length K")
    perplexity: float = Field(ge=1.0, description="exp(entropy in nats): K when uniform, 1 when constant")
    utilisation: float = Field(ge=0.0, le=1.0, description="fraction of codes used at least once")
    dead_codes: list[int]


class TupleUsage(_Strict):
    """One frequent code tuple."""

    codes: list[int]
    count: int = Field(ge=0)
    fraction: float = Field(ge=0.0, le=1.0)
    cumulative: float = Field(ge=0.0, le=1.0, description="frames covered by this and all more frequent tuples")


class TaskInformation(_Strict):
    """NMI between the task and one labeling, beside its level under permuted tasks."""

    labeling: str = Field(description="'position J' or 'tuple'")
    nmi: float | None = Field(ge=0.0, le=1.0, description="null when the frames hold a single task")
    nmi_chance: float | None = Field(
        ge=0.0, le=1.0, description="mean NMI against seeded permutations of the task labels"
    )
    mutual_information: float = Field(ge=0.0, description="nats")


class CodebookSection(_Strict):
    """Usage per position and across positions."""

    num_frames: int = Field(ge=0)
    positions: list[PositionUsage]
    distinct_tuples: int = Field(ge=0)
    top_tuples: list[TupleUsage]


class TaskSection(_Strict):
    """Per-task code histograms and the task-code information."""

    nmi_normalisation: Literal["arithmetic"] = Field(
        "arithmetic", description="NMI = I(code; task) / ((H(code) + H(task)) / 2), as sklearn's default"
    )
    names: list[str]
    frames: dict[str, int]
    histograms: dict[str, list[list[int]]] = Field(description="task -> (n_s, K) frames per code")
    information: list[TaskInformation]


class CodeMotion(_Strict):
    """Mean end-effector motion over the next `horizon` frames of one code or tuple; per-arm lists."""

    codes: list[int]
    count: int = Field(ge=0)
    translation_mean: list[list[float]] = Field(description="(n_arms, 3) metres, world frame")
    translation_std: list[list[float]] = Field(description="(n_arms, 3) metres, per axis")
    distance_mean: list[float]
    rotation_angle_deg: list[float] = Field(description="angle of the mean rotation vector of R(t+h) R(t)^T")
    rotation_axis: list[list[float]] = Field(description="unit axis (world frame) of the mean rotation vector")
    rotation_abs_deg: list[float] = Field(description="mean per-frame rotation angle")
    gripper_change: list[float] = Field(description="mean g(t+h) - g(t); -1 closes, +1 opens")
    gripper_close_fraction: list[float]
    gripper_open_fraction: list[float]
    consistency: float | None = Field(description="mean pairwise cosine of the translation directions")
    consistency_random: float | None = Field(description="same score under a seeded permutation of the codes")
    directions: int = Field(ge=0, description="frames that moved enough to have a direction")
    description: str


class LabelingMotion(_Strict):
    """Code-to-motion table of one code position, or of the top tuples."""

    labeling: str
    consistency: float | None = Field(description="mean over codes, weighted by their direction counts")
    consistency_random: float | None
    codes: list[CodeMotion]


class MotionSection(_Strict):
    """Code to motion, for every position and the most frequent tuples."""

    horizon: int = Field(
        gt=0,
        description="frames from t to the end of the motion, t + horizon (keypose futures: the mean span, rounded)",
    )
    future: Literal["stride", "keypose"] = Field(
        "stride", description="the run's options.future: motion over w * stride frames, or to the next keypose"
    )
    frames: int = Field(ge=0, description="frames whose horizon ends inside their episode: the only ones counted here")
    min_distance_m: float = Field(description="frames moving less have no direction and no consistency vote")
    consistency_definition: str
    permutations: int = Field(gt=0)
    positions: list[LabelingMotion]
    tuples: LabelingMotion


class TransferScene(_Strict):
    """One scene of the transfer figure."""

    episode: int
    frame: int
    task: str
    encoded_codes: list[int] = Field(description="the codes the encoder itself gives this frame")
    moving_fraction: float | None = Field(
        description="valid pixels whose predicted point moved more than the threshold"
    )
    mean_displacement: list[float] | None = Field(description="mean (x, y, z) metres of the moving points")


class TransferSection(_Strict):
    """A fixed code tuple applied to several scenes through the pretrained denoisers."""

    codes: list[int]
    move_threshold_m: float
    png: str
    scenes: list[TransferScene]
    mean_displacement: list[float] | None = Field(description="over the moving points of all scenes")
    description: str | None = Field(description="the mean displacement in words")


class ProbeInput(_Strict):
    """Held-out scores of one input of the probe (pooled over the episode folds)."""

    input: str = Field(description="'codes', 'observation', 'codes+observation' or 'chance'")
    features: int = Field(ge=0, description="columns of the input (0 for chance: the training mean / majority)")
    displacement_median_cm: float | None = Field(
        description="median over samples and arms of |predicted - true| next-keypose displacement, cm"
    )
    displacement_mean_cm: float | None = Field(description="the same error's mean, cm")
    displacement_r2: float | None = Field(
        description="1 - SSE / SST over all arms and axes; about 0 or below for chance, 1 for an exact fit"
    )
    gripper_accuracy: float = Field(ge=0.0, le=1.0, description="per (sample, arm) gripper-change class")
    gripper_balanced_accuracy: float = Field(
        ge=0.0, le=1.0, description="per arm the mean recall over the classes present, mean over arms"
    )
    lambdas: list[float] = Field(description="ridge strength chosen by inner episode CV, per fold")


class ProbeSection(_Strict):
    """What the codes at t know about the next keypose, against the raw observation and chance."""

    status: Literal["ok", "skipped"]
    message: str | None = Field(None, description="why the probe was skipped")
    samples: int = Field(ge=0, description="keypose samples (observed frame -> next keypose)")
    episodes: int = Field(ge=0, description="episodes holding samples")
    folds: int = Field(ge=0, description="cross-validation folds split by episode: min(5, episodes)")
    arms: int = Field(ge=0)
    dense_stride: int = Field(ge=0, description="observed frames per segment: every Nth, 0 = keyposes only")
    observation_definition: str
    gripper_classes: dict[str, int] = Field(
        default_factory=dict, description="(sample, arm) pairs per gripper change: none, close, open"
    )
    inputs: list[ProbeInput] = Field(default_factory=list)


class InspectReport(_Strict):
    """What the codebook of a pretraining run learned on a dataset (`geomola inspect-codes --json`)."""

    report_version: str = INSPECT_REPORT_VERSION
    dataset: DatasetRef
    run: RunRef
    episodes: Literal["all", "train", "val"]
    episode_indices: list[int]
    codebook: CodebookSection
    tasks: TaskSection
    motion: MotionSection
    transfer: TransferSection | None = None
    probe: ProbeSection | None = Field(None, description="null with --no-probe")
    plots: list[str] = Field(default_factory=list)
