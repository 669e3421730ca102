"""Shared test settings: one torch thread (tiny nets run faster and reproducibly on 2 cores)."""

import torch

torch.set_num_threads(1)
