"""Fixtures of the diagnostics tests (stand-ins live in diag_toys.py)."""

from __future__ import annotations

import pytest
from diag_toys import TinyTokenModel


@pytest.fixture
def tiny_token_model():
    return TinyTokenModel()
