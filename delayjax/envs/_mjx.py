"""Imports ``mujoco.mjx`` once, without the line it prints to stdout when the optional Warp
backend (``mujoco-mjx[warp]``, which delayjax does not use) is not installed."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

__all__ = ["mjx"]
