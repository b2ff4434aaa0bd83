"""Fixtures shared by the ONNX Runtime encoder tests (``test_ort*.py``): a weights cache of the module's own,
the ``paper`` preset's perception with tiny random ViTs at a 10x20 grid, and two bundled frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A fresh weights cache (``STEREOPATCH_WEIGHTS_CACHE``) for the module: graphs are exported there."""
    d = tmp_path_factory.mktemp("weights")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("STEREOPATCH_WEIGHTS_CACHE", str(d))
        yield d


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    """``(folder, config)`` of the tiny random paper perception (``tiny_paper_perception``, 10x20 grid)."""
    from stereopatch.encoders.testing import tiny_paper_perception

    d = tmp_path_factory.mktemp("tiny_paper")
    return d, tiny_paper_perception(d, grid=(10, 20))


@pytest.fixture(scope="module")
def tiny_paper(tiny_dir, cache_dir):
    """The tiny paper perception, one per module (a module may change its weights)."""
    from stereopatch.model.perception import Perception

    return Perception(tiny_dir[1])


@pytest.fixture(scope="module")
def frames():
    """RGB and depth ``(2, ...)`` of two frames of the first bundled ``stack_extract`` episode."""
    from stereopatch.data.store import list_episodes, open_episode

    ep = open_episode(list_episodes(ROOT / "sample_data" / "episodes" / "stack_extract")[0])
    obs = [ep.observation(t) for t in (0, len(ep) // 2)]
    return torch.from_numpy(np.stack([o.rgb for o in obs])), torch.from_numpy(np.stack([o.depth for o in obs]))
