"""Fixtures of the app tests: one small data folder per test session (tiny untrained policies, a few
synthetic frames), shared by every test that only reads it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from app_toys import make_data  # noqa: E402


@pytest.fixture(scope="session")
def app_data(tmp_path_factory) -> dict[str, Path]:
    import torch

    torch.set_num_threads(1)
    return make_data(tmp_path_factory.mktemp("app_data"))


@pytest.fixture(scope="session")
def session(app_data):
    from workbench.session import Session

    pols = sorted(p for p in app_data["policies"].iterdir())
    return Session(pols, [app_data["stack"]], data_roots=[app_data["root"]])
