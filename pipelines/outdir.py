"""Where a conversion writes: up-front checks of RAW and OUT, the staging folder of --overwrite, the swap.

`--overwrite` never deletes OUT before the new dataset is complete: the new one is written into
a staging folder beside OUT (``.NAME.new``) and swapped in by two renames when its manifest is
written. A swap cut between its renames is finished (or undone) by the next run.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from geomola.errors import InputError


def staging_path(out: Path) -> Path:
    """The folder an --overwrite conversion writes before it replaces OUT."""
    out = Path(out).absolute()
    return out.with_name(f".{out.name}.new")


def retired_path(out: Path) -> Path:
    """Where the old OUT waits during the swap, removed once the new one is in place."""
    out = Path(out).absolute()
    return out.with_name(f".{out.name}.old")


def _inside(child: Path, parent: Path) -> bool:
    """Whether `child` is `parent` or lies under it (both resolved)."""
    return child == parent or parent in child.parents


def check_paths(raw: Path, out: Path) -> None:
    """Refuse, before any work, an OUT that overlaps RAW, is a file, or cannot be created or written."""
    raw_r, out_r = Path(raw).resolve(), Path(out).resolve()
    if _inside(raw_r, out_r):
        what = "is RAW itself" if raw_r == out_r else f"holds RAW ({raw})"
        raise InputError(out, f"{what}; converting into it could delete the recordings: choose an OUT outside RAW")
    if _inside(out_r, raw_r):
        raise InputError(out, f"lies inside RAW ({raw}); choose an OUT outside the recordings")
    if out_r.exists() and not out_r.is_dir():
        raise InputError(out, "is a file, not a dataset folder")
    parent = out_r.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(parent, f"is a file, so OUT {out} cannot be created under it")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(
            parent, f"is not writable: cannot create OUT {out} (nor its lock and staging folder beside it)"
        )
    if out_r.exists() and not os.access(out_r, os.W_OK | os.X_OK):
        raise InputError(out, "is not writable")


def recover_swap(out: Path, manifest_name: str) -> None:
    """Finish or undo an --overwrite swap that was cut between its two renames (OUT missing)."""
    out = Path(out)
    old, new = retired_path(out), staging_path(out)
    if out.exists() or not old.exists():
        if old.exists():
            shutil.rmtree(old)  # the swap completed; only the clean-up was cut
        return
    if (new / manifest_name).is_file():
        os.rename(new, out)
        shutil.rmtree(old)
    else:
        os.rename(old, out)


def swap_in(new: Path, out: Path) -> None:
    """Replace OUT by the complete dataset `new`: OUT aside, `new` into place, the old one removed."""
    old = retired_path(out)
    if old.exists():
        shutil.rmtree(old)
    os.rename(out, old)
    os.rename(new, out)
    shutil.rmtree(old)
