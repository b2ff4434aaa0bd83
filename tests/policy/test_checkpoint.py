"""Checkpoints: round trips give identical actions; every bad-checkpoint case gives its own message."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from policy_toys import obs_list, tiny_cfg, tiny_policy

from stereopatch.checkpoint.store import CheckpointError, describe, load_policy, save_policy, sha256_file
from stereopatch.cli import main as cli_main
from stereopatch.core.config import EncoderConfig


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A trained-looking DP checkpoint (live and EMA weights differ) and an ACT one."""
    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for head in ("act", "dp"):
        p = tiny_policy(head)
        p.ema_update()
        with torch.no_grad():
            for q in p.trainable_parameters():
                q.add_(0.01 * torch.randn_like(q))
        p.ema_update()
        out[head] = (p, save_policy(p, root / head))
    return out


def _copy(saved, head, tmp_path):
    dst = tmp_path / f"{head}_copy"
    shutil.copytree(saved[head][1], dst)
    return dst


def _edit_config(d, fn):
    meta = json.loads((d / "config.json").read_text())
    fn(meta)
    (d / "config.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("head", ["act", "dp"])
def test_round_trip_gives_identical_actions(saved, head):
    p, d = saved[head]
    q = load_policy(d)
    obs = obs_list(3, seed=11)
    noise = p.sample_noise(3, seed=2)
    np.testing.assert_array_equal(p.infer(obs, noise=noise).actions, q.infer(obs, noise=noise).actions)
    assert q.cfg == p.cfg and q.stats == p.stats
    if head == "dp":  # the live (training) weights survive too, and differ from the EMA ones
        t, _ = p.to_tensors(obs)
        args = (p.features(t["rgb"], t["depth"]), t["wrist"], t["state"])
        a_live = p.forward_from_features(*args, noise=noise, use_ema=False)[0]
        torch.testing.assert_close(q.forward_from_features(*args, noise=noise, use_ema=False)[0], a_live,
                                   rtol=0, atol=0)
        assert (a_live - p.forward_from_features(*args, noise=noise)[0]).abs().max() > 1e-6
        assert q.ema_step == p.ema_step == 2
    assert sorted(f.name for f in d.iterdir()) == ["config.json", "model.safetensors", "stats.json"]


def test_inference_only_checkpoint_keeps_the_ema_weights(saved, tmp_path):
    p, d = saved["dp"]
    small = save_policy(p, tmp_path / "small", training_state=False)
    assert (small / "model.safetensors").stat().st_size < 0.6 * (d / "model.safetensors").stat().st_size
    q = load_policy(small)
    obs = obs_list(2, seed=3)
    noise = p.sample_noise(2, seed=1)
    np.testing.assert_array_equal(p.infer(obs, noise=noise).actions, q.infer(obs, noise=noise).actions)


def test_config_json_describes_the_policy(saved):
    p, d = saved["act"]
    meta = json.loads((d / "config.json").read_text())
    assert meta["format"] == "stereopatch-policy" and meta["schema_version"] == 1
    assert meta["policy"]["perception"]["variant"] == "stereopatch"
    assert meta["encoders"]["rgb"]["kind"] == "compact_rgb" and meta["encoders"]["rgb"]["weights"] == "model.safetensors"
    assert meta["weights"]["sha256"] == sha256_file(d / "model.safetensors")
    assert meta["parameters"]["trainable"] == sum(q.numel() for q in p.trainable_parameters())
    assert json.loads((d / "stats.json").read_text())["schema"] == 1


@pytest.mark.parametrize("name", ["model.safetensors", "config.json", "stats.json"])
def test_missing_file(saved, tmp_path, name):
    d = _copy(saved, "act", tmp_path)
    (d / name).unlink()
    with pytest.raises(CheckpointError, match=f"incomplete: missing {name}"):
        load_policy(d)


def test_missing_directory(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_policy(tmp_path / "nope")


def test_truncated_safetensors(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    f = d / "model.safetensors"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_policy(d)


def test_corrupted_safetensors_header(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    f = d / "model.safetensors"
    b = bytearray(f.read_bytes())
    b[8:40] = b"\xff" * 32  # inside the JSON header
    f.write_bytes(bytes(b))
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_policy(d)


def test_corrupted_tensor_bytes_fail_the_hash(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    f = d / "model.safetensors"
    b = bytearray(f.read_bytes())
    b[-100:-90] = b"\x00" * 10  # tensor data: the header still parses
    f.write_bytes(bytes(b))
    with pytest.raises(CheckpointError, match="does not match the sha256"):
        load_policy(d)
    load_policy(d, verify=False)  # explicitly unverified: loads


def test_unknown_schema_version(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    _edit_config(d, lambda m: m.update(schema_version=99))
    with pytest.raises(CheckpointError, match="schema version 99"):
        load_policy(d)


def test_invalid_json_and_foreign_config(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    (d / "config.json").write_text('{"format": "stereopatch-policy", ')
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_policy(d)
    (d / "config.json").write_text('{"model_type": "bert"}')
    with pytest.raises(CheckpointError, match="not a StereoPatch policy config"):
        load_policy(d)


def test_bad_stats(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    (d / "stats.json").write_text('{"schema": 1, "state": {"mean": [0]}}')
    with pytest.raises(CheckpointError, match="stats"):
        load_policy(d)


def test_shape_mismatch(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    _edit_config(d, lambda m: m["policy"]["act"].update(d_model=48))
    with pytest.raises(CheckpointError, match=r"shape mismatches \(100\): .*head\.cls: file \(1, 32\), config builds \(1, 48\)"):
        load_policy(d)


def test_config_naming_absent_encoder_weights(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    missing = tmp_path / "no" / "dinov3-vits16"

    def edit(m):
        m["policy"]["perception"]["rgb"].update(kind="dinov3", path=str(missing))
        m["encoders"]["rgb"] = {"kind": "dinov3", "class": "DINOv3Encoder", "out_dim": 384, "patch": 16,
                                "n_prefix": 5, "path": str(missing), "weights": "external",
                                "files": {str(missing / "model.safetensors"): {"sha256": "0" * 64, "bytes": 1}}}
    _edit_config(d, edit)
    with pytest.raises(CheckpointError, match=r"rgb encoder \(dinov3\) needs weights that are absent.*does not exist"):
        load_policy(d)


def test_encoder_weights_whose_hash_changed(saved, tmp_path):
    d = _copy(saved, "act", tmp_path)
    enc = tmp_path / "dinov3"
    enc.mkdir()
    (enc / "config.json").write_text('{"model_type": "dinov3_vit"}')
    (enc / "model.safetensors").write_bytes(b"original weights")
    files = {str(f): {"sha256": sha256_file(f), "bytes": f.stat().st_size} for f in sorted(enc.iterdir())}

    def edit(m):
        m["policy"]["perception"]["rgb"].update(kind="dinov3", path=str(enc))
        m["encoders"]["rgb"] = {"kind": "dinov3", "path": str(enc), "weights": "external", "files": files}
    _edit_config(d, edit)
    (enc / "model.safetensors").write_bytes(b"retrained weights")
    with pytest.raises(CheckpointError, match=r"weights changed since the checkpoint was saved: .*model\.safetensors"):
        load_policy(d)
    info = describe(d)
    assert info["encoders"]["rgb"]["status"] == "problem" and info["problems"]


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".ckpt"])
def test_pickle_files_are_refused(tmp_path, suffix):
    f = tmp_path / f"policy{suffix}"
    f.write_bytes(b"\x80\x04not really a pickle")
    with pytest.raises(CheckpointError, match="pickle.*arbitrary code"):
        load_policy(f)
    d = tmp_path / "dir"
    d.mkdir()
    (d / f"model{suffix}").write_bytes(b"\x80\x04")
    with pytest.raises(CheckpointError, match="pickle files are refused"):
        load_policy(d)
    with pytest.raises(CheckpointError, match="directory"):
        save_policy(tiny_policy("act"), tmp_path / f"out{suffix}")


def test_real_encoder_is_recorded_by_hash_not_copied(tmp_path):
    pytest.importorskip("transformers")
    from stereopatch.encoders import testing

    enc_dir = testing.save_random_dinov3(tmp_path / "dinov3", size="tiny")
    cfg = tiny_cfg("act")
    perc = dataclasses.replace(cfg.perception, image_size=(64, 128),
                               rgb=EncoderConfig(kind="dinov3", path=str(enc_dir), patch=16))
    from stereopatch.model.policy import build_policy

    p = build_policy(dataclasses.replace(cfg, perception=perc)).eval()
    d = save_policy(p, tmp_path / "ckpt")
    meta = json.loads((d / "config.json").read_text())
    rec = meta["encoders"]["rgb"]
    assert rec["weights"] == "external" and any(k.endswith("model.safetensors") for k in rec["files"])
    from safetensors import safe_open

    with safe_open(str(d / "model.safetensors"), "pt") as f:
        assert not any(k.startswith("perception.rgb_encoder.") for k in f.keys())
        assert any(k.startswith("perception.depth_encoder.") for k in f.keys())  # compact: stored
    rng = np.random.default_rng(0)
    o = obs_list(1)[0]
    o = o.replace(rgb=rng.integers(0, 256, (64, 128, 3), dtype=np.uint8),
                  depth=np.full((64, 128), 0.9, np.float32), camera=None)
    q = load_policy(d)
    np.testing.assert_array_equal(p.infer(o).actions, q.infer(o).actions)
    moved = tmp_path / "moved"
    shutil.move(str(enc_dir), moved)
    with pytest.raises(CheckpointError, match="absent"):
        load_policy(d)
    q2 = load_policy(d, encoder_paths={"rgb": str(moved)})
    np.testing.assert_array_equal(p.infer(o).actions, q2.infer(o).actions)


def test_checkpoint_info_cli(saved, capsys):
    _, d = saved["dp"]
    assert cli_main(["checkpoint", "info", str(d)]) == 0
    text = capsys.readouterr().out
    assert "trainable" in text and "frozen" in text and "compact_rgb" in text and "stats" in text
    assert cli_main(["checkpoint", "info", str(d), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["head"] == "dp" and info["parameters"]["ema"] == info["parameters"]["trainable"]
    assert info["weights"]["ema"] == "separate" and info["problems"] == []
    assert set(info["stats"]) >= {"state", "action"}
    assert cli_main(["checkpoint", "info", str(d / "nope"), "--json"]) == 1
    assert "does not exist" in json.loads(capsys.readouterr().out)["error"]
