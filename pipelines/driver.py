"""The conversion driver shared by every source: plan, shard, decode in parallel, finish atomically.

OUT holds a plan file while a conversion runs; each shard is renamed into place when complete; the
manifest is written last. A run that is killed resumes from its completed shards when started
again with the same inputs and options (shards whose raw files changed since are converted
again). A run that fails removes what it wrote; `--overwrite` writes beside OUT and swaps the
new dataset in only when complete. A lock beside OUT keeps a second conversion out.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import uuid
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

import geomola
from geomola.data.camera_storage import GEOMETRIES
from geomola.data.dataset import LOW_DIM_ARRAYS, MANIFEST_NAME
from geomola.data.locks import folder_lock
from geomola.data.memory import heap_fragmentation_limited
from geomola.data.stage_times import StageTimes, active, recording, stage
from geomola.data.stats import statistics_from_shards
from geomola.data.store import EncodedFrame, FrameEncoder, ShardReader, ShardWriter, shard_name
from geomola.errors import GeomolaError, InputError
from geomola.pipelines.base import DatasetLayout, EpisodeInput, OpenedEpisode, Source, check_finite
from geomola.pipelines.fingerprint import changed_shards, input_fingerprints
from geomola.pipelines.outdir import check_paths, recover_swap, staging_path, swap_in
from geomola.schemas.models import Manifest, ShardInfo, SkippedInput

PLAN_NAME = ".convert-plan.json"
FRAMES_PER_TASK = 8


@dataclass
class ConvertOptions:
    """How to run a conversion (not what to convert: that is the source's own options)."""

    jobs: int = 1
    on_error: str = "fail"
    overwrite: bool = False
    episodes_per_shard: int = 16
    show_progress: bool = True
    seed: int = 0
    times: StageTimes | None = None  # where each stage's wall time goes (benchmarks/convert.py); None: untimed
    frames_per_task: int = FRAMES_PER_TASK  # frames decoded per call (and per task sent to a worker)
    store: str = "pointmap"  # each depth camera's points: "pointmap" (world xyz) or "depth" (pointmaps derived on read)

    def __post_init__(self) -> None:
        if self.on_error not in ("fail", "skip"):
            raise GeomolaError(f"--on-error must be 'fail' or 'skip', not {self.on_error!r}")
        if self.store not in GEOMETRIES:
            raise GeomolaError(f"--store must be one of {', '.join(GEOMETRIES)}, not {self.store!r}")
        if self.jobs < 1 or self.episodes_per_shard < 1 or self.frames_per_task < 1:
            raise GeomolaError("--jobs, --episodes-per-shard and frames per task must be at least 1")


@dataclass
class _Run:
    """State of one conversion run."""

    source: Source
    out: Path
    opts: ConvertOptions
    layout: DatasetLayout | None = None
    encoder: FrameEncoder | None = None
    pool: object | None = None
    skipped: list[SkippedInput] = field(default_factory=list)
    first: tuple[str, OpenedEpisode] | None = None  # the episode opened for the layout (key, opened): not opened twice


def _decode_chunk(source: Source, encoder: FrameEncoder, opened: OpenedEpisode, frames: list[int]):
    """Decode a chunk of frames and compress them; bad input comes back as the error object, so
    the ordered stream of results goes on."""
    try:
        decoded = source.decode_frames(opened.context, frames)
        return [encoder.encode(f, opened.meta.source_path, t) for f, t in zip(decoded, frames)]
    except InputError as exc:
        return exc
    except Exception as exc:  # noqa: BLE001 - a decoder's own failure (zlib, cv2, OS) is this episode's bad input
        return _foreign(opened.meta.source_path, f"frames {frames[0]}-{frames[-1]} cannot be decoded", exc)


def _worker_task(
    args: tuple[Source, FrameEncoder, OpenedEpisode, list[int], str, bool],
) -> tuple[list[EncodedFrame] | InputError, StageTimes | None]:
    """_decode_chunk in a worker process (--jobs > 1), with the worker's stage times when timed.

    The compressed images go to a spill file in `spill_dir` and only their offsets travel back:
    pickling megabytes of image bytes through the pool's pipe cost more than the decoding it
    parallelised.
    """
    source, encoder, opened, frames, spill_dir, timed = args
    times = StageTimes() if timed else None
    with recording(times):
        result = _decode_chunk(source, encoder, opened, frames)
        if not isinstance(result, InputError):
            with stage("interprocess"):
                _spill(result, Path(spill_dir) / f"{os.getpid()}-{frames[0]}-{uuid.uuid4().hex}.bin")
    return result, times


def _spill(frames: list[EncodedFrame], path: Path) -> None:
    """Move the frames' image bytes into one file; each frame keeps (offset, length) per image."""
    offset = 0
    with open(path, "wb") as f:
        for frame in frames:
            spans = {}
            for name, data in frame.images.items():
                f.write(data)
                spans[name] = (offset, len(data))
                offset += len(data)
            frame.images, frame.spill = spans, str(path)


def _unspill(frames: list[EncodedFrame]) -> list[EncodedFrame]:
    """Read spilled image bytes back (from the page cache) and remove the spill file."""
    if not frames or frames[0].spill is None:
        return frames
    path = Path(frames[0].spill)
    data = memoryview(path.read_bytes())  # slices share it: no copy per image
    path.unlink()
    for frame in frames:
        frame.images = {name: data[o : o + n] for name, (o, n) in frame.images.items()}
        frame.spill = None
    return frames


def _chunks(opened: OpenedEpisode, size: int) -> list[list[int]]:
    """An episode's frames split into decode tasks of `size` frames."""
    n = opened.meta.length
    return [list(range(i, min(i + size, n))) for i in range(0, n, size)]


def _ordered_results(run: _Run, tasks: Iterator[tuple], spill: Path) -> Iterator[list[EncodedFrame] | InputError]:
    """Results of `tasks` (source, encoder, opened episode, frames) in order; with a pool at most
    4 tasks per job are in flight (flat memory), their images spilled into files in `spill`."""
    if run.pool is None:
        yield from (_decode_chunk(*task) for task in tasks)
        return
    pending: deque = deque()
    window = 4 * run.opts.jobs
    times = active()

    def result(async_result) -> list[EncodedFrame] | InputError:
        with stage("wait"):
            value, worker_times = async_result.get()
        if worker_times is not None:
            times.merge(worker_times, prefix="workers/")
        if isinstance(value, InputError):
            return value
        with stage("interprocess"):
            return _unspill(value)

    for task in tasks:
        with stage("interprocess"):
            pending.append(run.pool.apply_async(_worker_task, ((*task, str(spill), times is not None),)))
        if len(pending) >= window:
            yield result(pending.popleft())
    while pending:
        yield result(pending.popleft())


def _plan(source: Source, items: list[EpisodeInput], opts: ConvertOptions) -> dict:
    """The conversion plan: inputs grouped into shards, everything that changes the output, and
    the fingerprints of the raw files (`inputs`, compared apart: a change redoes shards, not the run)."""
    keys = [it.key for it in items]
    groups = [keys[i : i + opts.episodes_per_shard] for i in range(0, len(keys), opts.episodes_per_shard)]
    return {
        "source": source.name,
        "options": source.options(),
        "seed": opts.seed,
        "store": opts.store,
        "shards": groups,
        "version": geomola.__version__,
        "inputs": input_fingerprints(source, items),
    }


def _resumable(folder: Path, plan: dict) -> bool:
    """Whether `folder` holds a killed conversion of the same plan; completed shards whose raw
    files changed since are removed (to be converted again) and half-written ones cleared."""
    plan_path = folder / PLAN_NAME
    if not plan_path.is_file() or (folder / MANIFEST_NAME).exists():
        return False
    try:
        saved = json.loads(plan_path.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(saved, dict) or {k: v for k, v in saved.items() if k != "inputs"} != {
        k: v for k, v in plan.items() if k != "inputs"
    }:
        return False
    for index in changed_shards(plan["shards"], saved.get("inputs") or {}, plan["inputs"]):
        shutil.rmtree(folder / "shards" / shard_name(index), ignore_errors=True)
    for stale in (folder / "shards").glob("*.tmp-*"):  # half-written by the killed run
        shutil.rmtree(stale, ignore_errors=True)
    _atomic_write_json(plan_path, plan)
    return True


def _start(folder: Path, plan: dict) -> None:
    """Create an empty conversion folder holding the plan."""
    folder.mkdir(parents=True, exist_ok=True)
    _atomic_write_json(folder / PLAN_NAME, plan)


def _prepare_out(out: Path, plan: dict, overwrite: bool) -> tuple[Path, bool]:
    """Where this run writes (OUT, or with --overwrite a staging folder beside it) and whether it resumes."""
    if out.exists() and any(out.iterdir()):
        if _resumable(out, plan):
            return out, True
        is_ours = (out / MANIFEST_NAME).exists() or (out / PLAN_NAME).exists()
        if not overwrite:
            what = (
                "a finished dataset"
                if (out / MANIFEST_NAME).exists()
                else "an unfinished conversion with other inputs or options"
                if is_ours
                else "other files"
            )
            raise InputError(out, f"already holds {what}; pass --overwrite to replace it")
        if not is_ours:
            raise InputError(out, "is not a GeoMoLa dataset folder; refusing to replace it with --overwrite")
        staging = staging_path(out)
        if staging.exists():
            if _resumable(staging, plan):
                return staging, True
            ours = (staging / PLAN_NAME).exists() or (
                staging / MANIFEST_NAME
            ).exists()  # a manifest: complete, swap cut off
            if not ours and any(staging.iterdir()):
                raise InputError(
                    staging, "is in the way of --overwrite's staging folder and is not a GeoMoLa conversion; remove it"
                )
            shutil.rmtree(staging)
        _start(staging, plan)
        return staging, False
    _start(out, plan)
    return out, False


def _atomic_write_json(path: Path, payload: dict) -> None:
    """Write JSON under a temporary name and rename it into place (strict JSON: NaN is refused)."""
    try:
        text = json.dumps(payload, indent=1, allow_nan=False)
    except ValueError as exc:
        raise InputError(path, f"would hold a non-finite number ({exc}); the inputs hold NaN or Inf") from None
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _foreign(path: str | Path, what: str, exc: Exception) -> InputError:
    """An InputError for a failure that is not a converter's own (zlib, cv2, OS), naming the file."""
    detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    kind = type(exc).__name__ if type(exc).__module__ == "builtins" else f"{type(exc).__module__}.{type(exc).__name__}"
    if isinstance(exc, OSError) and exc.filename and str(exc.filename) != str(path):
        detail = f"{exc.filename}: {detail}"
    return InputError(path, f"{what} ({kind}: {detail})")


def _skipped(item: EpisodeInput, exc: InputError) -> SkippedInput:
    """The skip record of an episode: its input, and the reason naming the file when it is another."""
    same = exc.path is None or Path(exc.path) == Path(item.path)
    return SkippedInput(path=item.path, reason=exc.problem if same else f"{exc.path}: {exc.problem}")


def _try_open(source: Source, item: EpisodeInput) -> OpenedEpisode | InputError:
    """An episode opened and checked, or the InputError saying why it cannot be."""
    try:
        with stage("read"):  # low-dim data; the source times its keyposes apart
            opened = source.open_episode(item)
        check_finite(opened)
        return opened
    except InputError as exc:
        return exc
    except Exception as exc:  # noqa: BLE001 - a reader's own failure (zlib, OS, h5py) is this episode's bad input
        return _foreign(item.path, "cannot be read", exc)


def _open_task(args: tuple[EpisodeInput, bool]) -> tuple[OpenedEpisode | InputError, StageTimes | None]:
    """_try_open in a worker process with the source it was forked with, and the worker's stage times when timed."""
    item, timed = args
    times = StageTimes() if timed else None
    with recording(times):
        return _try_open(_WORKER_SOURCE[0], item), times


_WORKER_SOURCE: list[Source] = []  # in a worker process: the conversion's source, inherited at fork


def _init_worker(source: Source) -> None:
    """Keep the source a worker was forked with (its caches too: CALVIN's annotations are not re-read)."""
    _WORKER_SOURCE[:] = [source]


def _opened(run: _Run, items: list[EpisodeInput]) -> list[OpenedEpisode | InputError]:
    """The episodes opened in order: in the pool when there is one (reading low-dim data is a quarter
    of a CALVIN frame's work: done in the parent it held two jobs far below twice one)."""
    known = dict([run.first]) if run.first else {}
    todo = [it for it in items if it.key not in known]
    if run.pool is None:
        opened = {it.key: _try_open(run.source, it) for it in todo}
    else:
        times = active()
        opened = {}
        for it, (value, worker_times) in zip(todo, run.pool.map(_open_task, [(it, times is not None) for it in todo])):
            if worker_times is not None:
                times.merge(worker_times, prefix="workers/")
            opened[it.key] = value
    return [known.get(it.key) or opened[it.key] for it in items]


def _kept(run: _Run, item: EpisodeInput, opened: OpenedEpisode | InputError) -> OpenedEpisode | None:
    """An opened episode; a failed one raises, or under --on-error skip is recorded and None returned."""
    if not isinstance(opened, InputError):
        return opened
    if run.opts.on_error == "fail":
        raise opened
    run.skipped.append(_skipped(item, opened))
    return None


def _write_shard(run: _Run, shard_index: int, items: list[EpisodeInput], progress: Progress, task) -> None:
    """Convert the episodes of one shard and rename it into place.

    Episodes are opened first (low-dim data only), then the decode tasks of all of them stream
    through the pool in order, so workers never idle at episode boundaries.
    """
    writer = ShardWriter(run.out / "shards" / shard_name(shard_index), shard_index, run.encoder)
    first_skip = len(run.skipped)
    try:
        opened_items = []
        for item, result in zip(items, _opened(run, items)):
            opened = _kept(run, item, result)
            if opened is None:
                progress.advance(task)
            else:
                opened_items.append((item, opened))
        size = run.opts.frames_per_task
        stream = _ordered_results(
            run,
            ((run.source, run.encoder, op, c) for _, op in opened_items for c in _chunks(op, size)),
            writer.tmp_path,
        )
        for item, opened in opened_items:
            remaining = [len(_chunks(opened, size))]

            def frames() -> Iterator[EncodedFrame]:
                while remaining[0]:
                    result = next(stream)
                    remaining[0] -= 1
                    if isinstance(result, InputError):
                        raise result
                    yield from result

            mark = writer.mark()
            try:
                writer.add_episode(opened.meta, frames())
            except InputError as exc:
                if run.opts.on_error == "fail":
                    raise
                writer.rollback(mark)
                run.skipped.append(_skipped(item, exc))
                for _ in range(remaining[0]):  # the failed episode's results still in the stream
                    next(stream)
            progress.advance(task)
        writer.close(skipped=run.skipped[first_skip:])
    except BaseException:
        writer.abort()
        raise


def _finish(run: _Run, plan: dict) -> Manifest:
    """Gather the shards into the manifest with statistics, written last and atomically."""
    shards, skipped, readers = [], [], []
    start = 0
    for i in range(len(plan["shards"])):
        rel = f"shards/{shard_name(i)}"
        reader = ShardReader(run.out / rel)
        skipped.extend(reader.meta.skipped)
        n_ep = len(reader.meta.episodes)
        if n_ep == 0:
            shutil.rmtree(run.out / rel)
            continue
        shards.append(
            ShardInfo(path=rel, episode_start=start, episode_end=start + n_ep, num_frames=reader.meta.num_frames)
        )
        readers.append(reader)
        start += n_ep
    if not shards:
        raise InputError(
            run.out, "no episode could be converted: " + "; ".join(f"{s.path}: {s.reason}" for s in skipped[:5])
        )
    names = [*LOW_DIM_ARRAYS, *(f"extras/{e}" for e in run.layout.extras)]
    with stage("statistics"):
        statistics = statistics_from_shards(readers, names)
    layout = run.layout
    manifest = Manifest(
        source=run.source.name,
        created_by=f"geomola {geomola.__version__}",
        fps=layout.fps,
        n_arms=layout.n_arms,
        joint_dim=layout.joint_dim,
        cameras=layout.cameras,
        num_episodes=start,
        num_frames=int(sum(s.num_frames for s in shards)),
        keypose_method=layout.keypose_method,
        conversion={
            "options": run.source.options(),
            "episodes_per_shard": run.opts.episodes_per_shard,
            "seed": run.opts.seed,
            "store": run.opts.store,
        },
        extras={k: list(v) for k, v in layout.extras.items()},
        statistics=statistics,
        shards=shards,
        skipped=skipped,
    )
    with stage("write"):
        _atomic_write_json(run.out / MANIFEST_NAME, manifest.model_dump(mode="json"))
    (run.out / PLAN_NAME).unlink()
    return manifest


def convert(source: Source, raw: Path, out: Path, opts: ConvertOptions | None = None) -> Manifest:
    """Convert every episode under `raw` into the dataset folder `out`; returns its manifest.

    RAW and OUT are checked before any work; OUT is locked for the whole run, so a second
    conversion into it fails at once and leaves this one's output alone.
    """
    opts = opts or ConvertOptions()
    raw, out = Path(raw), Path(out)
    if not raw.exists():
        raise InputError(raw, "does not exist")
    check_paths(raw, out)
    with folder_lock(out, "conversion"), heap_fragmentation_limited(), recording(opts.times):
        with stage("plan"):  # discovery, the plan with the raw files' fingerprints, the output folder
            recover_swap(out, MANIFEST_NAME)
            try:
                items = source.discover(raw)
            except OSError as exc:
                raise _foreign(getattr(exc, "filename", None) or raw, "cannot be listed", exc) from None
            if not items:
                raise InputError(raw, f"holds no {source.name} episodes")
            plan = _plan(source, items, opts)
            work, resuming = _prepare_out(out, plan, opts.overwrite)
        manifest = _convert_into(source, raw, work, items, plan, resuming, opts)
        if work != out:
            swap_in(work, out)
        return manifest


def stored_as(layout: DatasetLayout, geometry: str) -> DatasetLayout:
    """The layout with every depth camera's points stored as `geometry` ("pointmap" or "depth")."""
    cameras = [c.model_copy(update={"geometry": geometry}) if c.has_depth else c for c in layout.cameras]
    return dataclasses.replace(layout, cameras=cameras)


def _convert_into(
    source: Source, raw: Path, work: Path, items: list[EpisodeInput], plan: dict, resuming: bool, opts: ConvertOptions
) -> Manifest:
    """Run the plan into the folder `work`; on failure remove it (a kill leaves it to resume)."""
    run = _Run(source=source, out=work, opts=opts)
    by_key = {it.key: it for it in items}
    try:
        for item in items:  # the layout comes from the first episode that opens
            first = _kept(run, item, _try_open(source, item))
            if first is not None:
                try:
                    run.layout = stored_as(source.layout(first), opts.store)
                except InputError:
                    raise
                except Exception as exc:  # noqa: BLE001 - e.g. a first image that cv2 cannot read
                    raise _foreign(item.path, "cannot be read", exc) from None
                lay, run.first = run.layout, (item.key, first)
                run.encoder = FrameEncoder(lay.cameras, lay.n_arms, lay.joint_dim, lay.extras, seed=opts.seed)
                break
        if run.layout is None:
            raise InputError(
                raw, "no episode could be opened: " + "; ".join(f"{s.path}: {s.reason}" for s in run.skipped[:5])
            )
        run.skipped.clear()
        (work / "shards").mkdir(exist_ok=True)
        if opts.jobs > 1:
            run.pool = mp.get_context("fork").Pool(opts.jobs, initializer=_init_worker, initargs=(source,))
        with Progress(
            TextColumn(f"convert {source.name}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            disable=not (opts.show_progress and _is_terminal()),
        ) as progress:
            task = progress.add_task("episodes", total=len(items))
            for index, keys in enumerate(plan["shards"]):
                final = work / "shards" / shard_name(index)
                if resuming and final.exists():
                    progress.advance(task, len(keys))
                    continue
                _write_shard(run, index, [by_key[k] for k in keys], progress, task)
        return _finish(run, plan)
    except GeomolaError:
        shutil.rmtree(work, ignore_errors=True)  # the folder is ours from here on: leave nothing half-made
        raise
    except OSError as exc:  # writing failed (disk full, permissions changed): one clear line, nothing half-made
        shutil.rmtree(work, ignore_errors=True)
        raise _foreign(getattr(exc, "filename", None) or work, "cannot be written", exc) from None
    finally:
        if run.pool is not None:
            run.pool.terminate()


def _is_terminal() -> bool:
    """Whether stdout is an interactive terminal (progress bars only there)."""
    import sys

    return sys.stdout.isatty()
