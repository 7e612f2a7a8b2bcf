"""Headless MuJoCo rendering and the CUDA build of torch: import triton before MuJoCo loads OSMesa.

With ``MUJOCO_GL=osmesa`` (what :func:`sb3_sequel.render.configure_headless_gl` picks on a machine without a display
or GPU, and what the test command sets), ``import mujoco`` loads Mesa's OSMesa library; a later ``import triton``
(the CUDA build of torch imports it at an optimizer's first step, through ``torch._dynamo``) then kills the process
with a segmentation fault and no message. Imported the other way round, both work. ``import sb3_sequel`` therefore
imports triton first where that is needed (:func:`preload_triton`); a script that imports MuJoCo (or makes a MuJoCo
env) before ``sb3_sequel`` is warned.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import warnings

#: the MuJoCo backends that load Mesa's libraries into the process
MESA_BACKENDS = ("osmesa", "egl")


def preload_triton() -> bool:
    """Import triton now if MuJoCo's backend is OSMesa or EGL, triton is installed (the CUDA build of torch) and
    MuJoCo is not loaded yet; returns whether it did. Where MuJoCo came first, warn instead (importing triton then
    would crash at once)."""
    if os.environ.get("MUJOCO_GL", "").lower() not in MESA_BACKENDS or "triton" in sys.modules:
        return False
    try:
        if importlib.util.find_spec("triton") is None:
            return False
    except (ImportError, ValueError):
        return False
    if "mujoco" in sys.modules:
        warnings.warn(
            f"MuJoCo was imported with MUJOCO_GL={os.environ['MUJOCO_GL']} before triton: with the CUDA build of torch "
            "the process may crash (segmentation fault) at an optimizer's first step; import sb3_sequel (or triton) "
            "before MuJoCo or gymnasium's MuJoCo envs, or install the CPU build of torch (README, Troubleshooting)",
            stacklevel=3,
        )
        return False
    import triton  # noqa: F401

    return True
