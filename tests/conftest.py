"""Session setup: MuJoCo picks its OpenGL backend when first imported, so choose the headless
one (OSMesa) before any test module imports mujoco or dm_control."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
