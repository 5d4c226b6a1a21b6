import os

import torch

# mpe2 imports pygame; keep it headless.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# Small tensors: one thread is fastest and keeps runs reproducible on a shared machine.
torch.set_num_threads(1)
