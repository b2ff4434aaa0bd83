"""The headless diagnostics read stored frozen features (``stereopatch features``) instead of encoding:
with every encoder made to fail, attention / saliency / swap / support still answer, with the same
numbers as when they encode, as long as the frames are in the cache; without the cache they fail."""

import json

import pytest
from diag_toys import run_cli

from stereopatch.encoders.base import FrozenEncoder

COMMANDS = [
    ["attention", "--episode", "ep_b", "--frame", "2", "--row", "1", "--col", "3", "--maps"],
    ["saliency", "--episode", "ep_c", "--frame", "-1", "--maps"],
    ["swap", "--auto", "--phases", "0.5", "--per-pair"],
    ["swap", "--episode", "ep_a", "--frame", "1", "--donor-episode", "ep_d", "--donor-frame", "4"],
    ["support", "--episode", "ep_a", "--frame", "3", "--box", "31.5", "15.5", "47.5", "31.5"],
]


def _run(capsys, cmd, setup, *extra):
    rc, out, err = run_cli(capsys, cmd[0], "--policy", setup["policy"], "--episodes", setup["episodes"], *cmd[1:],
                           *extra, "--json")
    assert rc == 0, err
    return json.loads(out)


def test_diagnostics_read_the_feature_cache_and_run_no_encoder(setup, capsys, tmp_path, monkeypatch):
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.data.store import list_episodes
    from stereopatch.training.features import precompute

    cache = str(tmp_path / "features")
    encoded = [_run(capsys, c, setup, "--cache-dir", cache) for c in COMMANDS]  # empty cache: the encoders run
    summary = precompute(load_policy(setup["policy"]), list_episodes(setup["episodes"]), cache, progress=False)
    assert summary["frames"] == 24 and summary["frames_encoded"] == 24

    def no_encoder(self, raw):
        raise RuntimeError(f"{type(self).__name__} ran on {tuple(raw.shape)}")

    monkeypatch.setattr(FrozenEncoder, "encode_raw", no_encoder)
    for c, before in zip(COMMANDS, encoded):
        assert _run(capsys, c, setup, "--cache-dir", cache) == before, c[0]
    with pytest.raises(RuntimeError, match="Compact.*Encoder ran on"):
        _run(capsys, COMMANDS[0], setup, "--cache-dir", cache, "--no-feature-cache")
    with pytest.raises(RuntimeError, match="Compact.*Encoder ran on"):  # another root holds nothing
        _run(capsys, COMMANDS[1], setup, "--cache-dir", str(tmp_path / "elsewhere"))
