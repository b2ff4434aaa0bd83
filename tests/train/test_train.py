"""The trainer: cached and uncached runs give the same loss curve; resume continues the same run."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from stereopatch.core.config import ACTConfig, FusionConfig, WristConfig, get_preset
from stereopatch.training.train import TrainConfig, train


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from stereopatch.envs.collect import collect_episodes

    out = tmp_path_factory.mktemp("eps")
    collect_episodes("stack_extract", 3, str(out), seed=0, progress=False)
    return str(out)


def _tiny(head="act"):
    cfg = get_preset("compact")
    per = dataclasses.replace(cfg.perception, fusion=FusionConfig(width=32, heads=2))
    return dataclasses.replace(cfg, perception=per, head=head, wrist=WristConfig(channels=(8, 16)),
                               act=ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=1, cvae_layers=1,
                                             ffn_dim=64, dropout=0.1))


TC = TrainConfig(steps=6, batch_size=4, log_every=1, val_every=3, ckpt_every=3, warmup=2, val_fraction=0.0)


def _curve(res):
    return np.array([r["loss"] for r in res["log"]])


def test_cached_and_uncached_training_give_the_same_loss_curve(episodes, tmp_path):
    a = train(_tiny(), [episodes], str(tmp_path / "cached"), TC, cache_dir=str(tmp_path / "cache"), progress=False)
    b = train(_tiny(), [episodes], str(tmp_path / "uncached"), dataclasses.replace(TC, use_cache=False),
              progress=False)
    assert a["cache"]["misses"] == 3
    np.testing.assert_allclose(_curve(a), _curve(b), rtol=1e-4, atol=1e-6)
    # a second cached run reads the cache instead of recomputing
    c = train(_tiny(), [episodes], str(tmp_path / "cached2"), TC, cache_dir=str(tmp_path / "cache"), progress=False)
    assert c["cache"] == {"hits": 3, "misses": 0, "rebuilt_corrupt": 0, "stale_removed": 0}
    np.testing.assert_allclose(_curve(a), _curve(c), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("head", ["act", "dp"])
def test_resume_continues_the_same_run(episodes, tmp_path, head):
    from stereopatch.checkpoint.store import load_policy

    cfg = _tiny(head)
    full = train(cfg, [episodes], str(tmp_path / "full"), TC, cache_dir=str(tmp_path / "cache"), progress=False)
    part = train(cfg, [episodes], str(tmp_path / "part"), TC, cache_dir=str(tmp_path / "cache"), progress=False,
                 stop_at=3)
    assert part["step"] == 3
    rest = train(cfg, [episodes], str(tmp_path / "part"), TC, resume=True, cache_dir=str(tmp_path / "cache"),
                 progress=False)
    assert rest["step"] == 6
    np.testing.assert_allclose(_curve(rest), _curve(full), rtol=1e-5, atol=1e-7)
    pa, pb = load_policy(tmp_path / "full"), load_policy(tmp_path / "part")
    for (ka, va), (kb, vb) in zip(pa.state_dict().items(), pb.state_dict().items()):
        assert ka == kb
        torch.testing.assert_close(va, vb, rtol=1e-3, atol=1e-4)  # float noise through Adam
    log = [json.loads(x) for x in (tmp_path / "part" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 7))


def test_refuses_to_overwrite_a_run_and_to_resume_nothing(episodes, tmp_path):
    train(_tiny(), [episodes], str(tmp_path / "run"), dataclasses.replace(TC, steps=1), progress=False,
          cache_dir=str(tmp_path / "cache"))
    with pytest.raises(FileExistsError, match="--resume"):
        train(_tiny(), [episodes], str(tmp_path / "run"), TC, progress=False)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(_tiny(), [episodes], str(tmp_path / "empty"), TC, resume=True, progress=False)
    with pytest.raises(Exception, match="not a folder"):
        train(_tiny(), [str(tmp_path / "nowhere")], str(tmp_path / "x"), TC, progress=False)


@pytest.mark.parametrize("field, flag", [("state_dim", "--state-dim"), ("action_dim", "--action-dim")])
def test_episodes_of_another_width_are_one_line_naming_the_flag(episodes, tmp_path, field, flag):
    """The tabletop's state and action are 4 wide: a policy built for 7 is refused before any batch,
    naming the width the episodes have and the flag that sets it, and nothing is written."""
    from stereopatch.core.validation import DataError

    cfg = dataclasses.replace(_tiny(), **{field: 7})
    what = field.split("_")[0]
    with pytest.raises(DataError, match=rf"the training episodes' {what} is 4 wide but the policy's {field} is 7: "
                                        rf"pass {flag} 4"):
        train(cfg, [episodes], str(tmp_path / "run"), TC, progress=False, cache_dir=str(tmp_path / "cache"))
    assert not (tmp_path / "run" / "model.safetensors").exists()
