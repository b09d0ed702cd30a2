"""`geomola preview`: a PNG of an episode's keyposes a person can check at a glance.

Row per camera: RGB at each keypose with the end-effector projected into the image, and the
pointmap coloured by height; a wrong camera convention shows up as a marker off the gripper.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geomola.data.dataset import Dataset
from geomola.geometry import project_points

MAX_COLUMNS = 6


def preview_frames(ds: Dataset, episode: int) -> list[int]:
    """Frames shown: the first frame and the keyposes, at most MAX_COLUMNS of them."""
    ep = ds.episode(episode)
    frames = [0, *[int(k) for k in ep.keyposes if k != 0]]
    if len(frames) > MAX_COLUMNS:
        frames = [frames[int(round(i))] for i in np.linspace(0, len(frames) - 1, MAX_COLUMNS)]
    return frames


def render_preview(ds: Dataset, episode: int, out: Path) -> Path:
    """Write the preview PNG of `episode` to `out` and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = ds.episode(episode)
    frames = preview_frames(ds, episode)
    cams = [c for c in ds.manifest.cameras]
    rows = sum(2 if c.has_depth else 1 for c in cams)
    fig, axes = plt.subplots(rows, len(frames), figsize=(2.6 * len(frames), 2.6 * rows + 0.6), squeeze=False)
    pose = ep.get("ee_pose", frames)
    lo, hi = ds.statistics.scene_bounds.lo[2], ds.statistics.scene_bounds.hi[2]
    r = 0
    for cam in cams:
        rgb = ep.rgb(cam.name, frames)
        K, E = ep.intrinsics(cam.name, frames), ep.extrinsics(cam.name, frames)
        uv, depth = project_points(pose[:, :, :3].astype(np.float64), K.astype(np.float64), E.astype(np.float64))
        pm = ep.pointmap(cam.name, frames) if cam.has_depth else None
        for j, t in enumerate(frames):
            ax = axes[r, j]
            ax.imshow(rgb[j])
            for a in range(pose.shape[1]):
                if depth[j, a] > 0:
                    ax.plot(uv[j, a, 0], uv[j, a, 1], marker="+", color="yellow", markersize=14, markeredgewidth=2)
            ax.set_title(f"{cam.name} t={t}" + (" (key)" if t in ep.keyposes else ""), fontsize=8)
            ax.axis("off")
            if pm is not None:
                hax = axes[r + 1, j]
                im = hax.imshow(pm[j, ..., 2], cmap="viridis", vmin=lo, vmax=hi)
                hax.set_title(f"{cam.name} height (m)", fontsize=8)
                hax.axis("off")
        r += 2 if cam.has_depth else 1
    if any(c.has_depth for c in cams):
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="height z (m)")
    instruction = ep.instructions[0] if ep.instructions else ""
    fig.suptitle(f"episode {episode}: {ep.task} - {instruction!r} (+ = end-effector)", fontsize=10)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out)
    return out


def height_image(points: np.ndarray, lo: float, hi: float, cmap: str = "viridis") -> np.ndarray:
    """RGB image (H, W, 3) in [0, 1] of a pointmap (H, W, 3) coloured by z between lo and hi; invalid (NaN) grey."""
    from matplotlib import colormaps

    z = points[..., 2]
    valid = np.isfinite(z)
    t = np.clip((np.where(valid, z, lo) - lo) / max(hi - lo, 1e-6), 0, 1)
    img = colormaps[cmap](t)[..., :3]
    img[~valid] = 0.5
    return img


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Render a matplotlib Figure (no pyplot state) to PNG at `path` atomically: a temporary name, then a rename."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=dpi, format="png")
    tmp.replace(path)
    return path
