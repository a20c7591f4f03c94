"""The OpenGL backend of dm_control / mujoco (``MUJOCO_GL``), chosen before either is imported.

Recording proprioception needs none. When ``MUJOCO_GL`` is unset this module sets it to ``disable`` at import (no
GLFW probing, no warnings), and :func:`configure_gl` switches it to ``egl`` or ``osmesa`` for pixels, as long as
neither dm_control nor mujoco has been imported yet (the backend is fixed at their import). Import this module
before dm_control: ``plants.mujoco.simulators`` and ``plants.mujoco.plants`` do.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

_USER_GL = os.environ.get("MUJOCO_GL")
if _USER_GL is None and "dm_control" not in sys.modules and "mujoco" not in sys.modules:
    os.environ["MUJOCO_GL"] = "disable"

NO_GL = "--pixels needs an OpenGL backend (EGL or OSMesa); none found: install libegl1 or libosmesa6"
_GL_OFF = ("disable", "disabled", "off", "false", "0")


def _sim_imported() -> bool:
    return "dm_control" in sys.modules or "mujoco" in sys.modules


def configure_gl(pixels: bool = False) -> str:
    """Choose MUJOCO_GL before dm_control / mujoco are imported; returns the value in force.

    The user's MUJOCO_GL is always kept. Otherwise: for pixels 'egl' if libEGL is found, else 'osmesa' if
    libOSMesa is, else 'disable'; without pixels 'disable'.
    """
    if _USER_GL is not None or _sim_imported():
        return os.environ.get("MUJOCO_GL", "")
    wanted = "disable"
    if pixels:
        wanted = ("egl" if ctypes.util.find_library("EGL") else
                  "osmesa" if ctypes.util.find_library("OSMesa") else "disable")
    os.environ["MUJOCO_GL"] = wanted
    return wanted


def pixel_backend() -> str:
    """The backend for rendering, or RuntimeError (one line) when there is none."""
    backend = configure_gl(True).lower()
    if backend in _GL_OFF:
        if _USER_GL is not None:
            raise RuntimeError(f"--pixels needs an OpenGL backend (EGL or OSMesa); MUJOCO_GL={_USER_GL} turns "
                               f"rendering off: unset it or set MUJOCO_GL=egl")
        if (ctypes.util.find_library("EGL") or ctypes.util.find_library("OSMesa")) and _sim_imported():
            raise RuntimeError("--pixels: dm_control was already loaded without OpenGL in this process "
                               "(MUJOCO_GL=disable); record pixels from a fresh process or set MUJOCO_GL=egl first")
        raise RuntimeError(NO_GL)
    return backend


