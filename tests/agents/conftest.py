"""Shared set-up of the agents tests."""

from __future__ import annotations

import torch

# The networks are tiny and the test machine's cores are shared: one torch thread is
# many times faster than two contending ones.
torch.set_num_threads(1)
