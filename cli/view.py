"""`geomola view OUT --episode K`: an episode as a rerun recording (.rrd), optionally with a policy's predictions."""

from __future__ import annotations

from pathlib import Path

import typer

from geomola.cli.console import console
from geomola.cli.options import Threads, apply_threads, parse_list
from geomola.cli.usage import bad_value


def check_episode(ds, episode: int) -> None:
    """A usage mistake (exit 2) when --episode is not an episode of the dataset."""
    if not 0 <= episode < len(ds):
        bad_value(f"episode {episode} out of range: {ds.path} has episodes 0..{len(ds) - 1}", "--episode")


def view(
    out: Path = typer.Argument(..., help="converted dataset folder"),
    episode: int = typer.Option(0, "--episode", "-e", help="episode index"),
    rrd: Path = typer.Option(None, "--rrd", help="recording to write (default: OUT/views/episode_K.rrd)"),
    policy: Path = typer.Option(
        None, "--policy", help="policy run: add its predicted next keyposes beside the true ones"
    ),
    latents: Path = typer.Option(None, "--latents", help="pretraining run: add the motion-latent code tuple per frame"),
    cameras: str = typer.Option(
        None, "--cameras", help="comma-separated cameras whose points are drawn (default: all with depth)"
    ),
    max_points: int = typer.Option(None, "--max-points", min=1, help="at most this many points per camera and frame"),
    every: int = typer.Option(1, "--every", min=1, help="log every k-th frame only (keyposes are always kept)"),
    voxel: float = typer.Option(None, "--voxel", min=0.0, help="voxel downsampling edge in metres (open3d)"),
    clean: bool = typer.Option(False, "--clean", help="drop flying points by statistical outlier removal (open3d)"),
    device: str = typer.Option("cpu", "--device", help="device of the policy / encoder"),
    spawn: bool = typer.Option(False, "--spawn", help="open the rerun viewer on the recording afterwards"),
    threads: Threads = None,
) -> None:
    """Write a rerun recording of one episode: points, posed cameras, end-effector paths, keyposes, gripper,
    instruction. Example: geomola view out/rlbench --episode 0 --max-points 20000 --policy runs/policy"""
    import geomola
    from geomola.eval.outliers import make_point_filter
    from geomola.eval.rerun_view import predict_keyposes, recorded_frames, spawn_viewer, write_recording
    from geomola.runs.progress import Progress

    ds = geomola.open_dataset(out)
    check_episode(ds, episode)
    point_filter = make_point_filter(voxel, clean)
    predictions = []
    if policy is not None or latents is not None:
        apply_threads(threads)
    if policy is not None:
        predictions = predict_keyposes(geomola.Policy.load(policy, device=device), ds.episode(episode))
    codes = None
    if latents is not None:
        from geomola.runs.codes import assignments
        from geomola.runs.latent_run import load_run

        codes = assignments(load_run(latents, device=device), ds, [episode], show_progress=False)[0][episode]
    path = rrd or Path(out) / "views" / f"episode_{episode}.rrd"
    with Progress(len(recorded_frames(ds.episode(episode), every, predictions)), "recording") as bar:
        write_recording(
            ds,
            episode,
            path,
            cameras=parse_list(cameras) or None,
            max_points=max_points,
            every=every,
            point_filter=point_filter,
            predictions=predictions,
            codes=codes,
            progress=bar.advance,
        )
    for p in predictions:
        console.print(
            f"t={p.frame} -> key t={p.target_frame}: predicted keypose off by "
            + ", ".join(f"{e:.0f} mm" for e in p.error_mm)
        )
    console.print(f"wrote {path} (open with: rerun {path})")
    if spawn:
        spawn_viewer(path)


def register(app: typer.Typer) -> None:
    """Attach `geomola view` to the app."""
    app.command("view")(view)
