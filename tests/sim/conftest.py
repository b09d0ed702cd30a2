"""Shared set-up of the ALOHA sim tests: skip cleanly where MuJoCo, gym-aloha or headless GL is missing."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def gl_ok() -> None:
    """Skip the test when no headless OpenGL context can be made (MUJOCO_GL=egl or osmesa)."""
    mujoco = pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'geomola[sim]')")
    try:
        ctx = mujoco.GLContext(8, 8)
        ctx.make_current()
        ctx.free()
    except Exception as exc:  # noqa: BLE001 - any GL failure means: cannot render here
        pytest.skip(f"no headless OpenGL ({os.environ.get('MUJOCO_GL')}): {exc}")
