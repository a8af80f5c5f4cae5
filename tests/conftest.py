import os

# dm-control needs no renderer for state-based tests; rendering tests set MUJOCO_GL=egl themselves.
os.environ.setdefault("MUJOCO_GL", "disable")

import torch

# The tests use tiny networks, for which one thread is fastest; several threads per process
# oversubscribe a small CI machine and slow every update by an order of magnitude.
torch.set_num_threads(1)
