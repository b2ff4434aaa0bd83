"""Fixtures of the remote-policy tests: a real policy server (the server package's own command line
serving a sample checkpoint through ``stereopatch.remote.serve_native``) in a subprocess on 127.0.0.1."""

from __future__ import annotations

import pytest

import remote_helpers as H


@pytest.fixture(scope="module")
def server():
    """A policy server serving ``sample_data/policies/stereopatch_act`` (no token, loopback)."""
    srv = H.start_server(H.ACT)
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def local_act():
    from stereopatch.checkpoint.store import load_policy

    return load_policy(H.ACT)
