import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering through Mesa on CPU-only machines
