"""Policy tests share a 2-core machine with other test runs: one intra-op thread keeps them polite."""

from __future__ import annotations

import torch

torch.set_num_threads(1)
