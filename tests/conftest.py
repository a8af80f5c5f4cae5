import os

# dm-control needs no renderer for state-based tests; rendering tests set MUJOCO_GL=egl themselves.
os.environ.setdefault("MUJOCO_GL", "disable")
