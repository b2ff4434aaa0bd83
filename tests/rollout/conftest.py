"""Fixtures of the rollout tests (real processes and sockets on 127.0.0.1, bounded timeouts)."""

from __future__ import annotations

import pytest

from rollout_helpers import save_compact_policy


@pytest.fixture(scope="session")
def compact_policy(tmp_path_factory):
    """An untrained compact StereoPatch-ACT checkpoint (built and saved here, never sample_data)."""
    return save_compact_policy(tmp_path_factory.mktemp("policy") / "compact_act")
