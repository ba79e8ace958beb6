import torch

torch.set_num_threads(1)  # see tests/models/conftest.py
