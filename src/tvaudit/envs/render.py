"""Offscreen rendering: which OpenGL backend MuJoCo uses, chosen before anything imports it.

MuJoCo fixes its GL backend (MUJOCO_GL) when it is first imported; a headless machine needs
egl (a GPU or Mesa's llvmpipe) or osmesa (software). `choose_gl()` keeps a user's setting, else
takes egl where a context can be made (probed in a child process), else osmesa.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys


@functools.cache
def _egl_works() -> bool:
    """Whether an EGL context can be made here (probed in a child, since a GL backend is fixed at import)."""
    probe = "from mujoco.egl import GLContext; c = GLContext(8, 8); c.make_current(); c.free()"
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    try:
        return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def choose_gl() -> str:
    """MUJOCO_GL as set by the user, else egl where it works, else osmesa (software)."""
    if "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = "egl" if _egl_works() else "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def check_gl() -> None:
    """Raise a clear error when MuJoCo was imported with another GL backend than MUJOCO_GL names now (it
    would fail later, e.g. with GLFW on a headless machine)."""
    from mujoco import gl_context

    from tvaudit.errors import TvauditError

    chosen = choose_gl()
    if gl_context._MUJOCO_GL != chosen:
        raise TvauditError(f"MuJoCo was imported with MUJOCO_GL={gl_context._MUJOCO_GL or '(unset)'}, before "
                           f"rendering chose {chosen}; set MUJOCO_GL={chosen} before starting Python")
