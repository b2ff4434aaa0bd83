"""``stereopatch train``: the command line's arguments resolved into a policy config and a training
recipe, then :func:`stereopatch.training.train.train`. Nothing heavy is imported at module level, so the
command's ``--help`` (built from this signature) answers without loading torch."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Literal

from stereopatch.core.config import PolicyConfig, from_dict, get_preset, with_head


def train_cli(data: list[str], out: str, preset: str = "compact",
              variant: Literal["stereopatch", "appearance", "geometry", "rgbd", "late_concat", "patch_mlp"] = "stereopatch",
              head: Literal["act", "dp"] = "act", steps: int | None = None, batch_size: int | None = None,
              lr: float = 3e-4, seed: int = 0, name: str | None = None, resume: bool = False, cache: bool = True,
              cache_dir: str | None = None, val_fraction: float = 0.1, ckpt_every: int = 2000, val_every: int = 500,
              log_every: int = 50, state_noise: float = 0.0, state_dropout: float = 0.0, chunk: int | None = None,
              dp_down_dims: tuple[int, ...] | None = None, config: str | None = None, threads: int | None = None,
              quiet: bool = False, device: str = "auto", grid: tuple[int, int] | None = None,
              token_pool: int | None = None, n_obs_steps: int | None = None, n_action_steps: int | None = None,
              dp_step_embed_dim: int | None = None, dp_obs_encoder: Literal["token_code", "spatial_softmax"] | None = None,
              dp_keypoints: int | None = None, dp_inference_steps: int | None = None,
              dp_clip_sample: bool | None = None, act_d_model: int | None = None, act_nheads: int | None = None,
              act_enc_layers: int | None = None, act_dec_layers: int | None = None, act_ffn_dim: int | None = None,
              fusion_width: int | None = None, fusion_bias_slope: float | None = None,
              dinov3: str | None = None, defm: str | None = None, compile: bool = False) -> int:  # noqa: A002
    """Train a policy on native episodes (behaviour cloning with the head's native loss).

    Run it under ``torchrun --nproc-per-node N -m stereopatch.cli train ...`` for data-parallel
    training on N GPUs (or N CPU processes); ``--batch-size`` is then the global batch.

    Args:
        data: episode folder(s) (each holding episode directories, e.g. from ``stereopatch collect``).
        out: run directory; it becomes a policy checkpoint (``--resume`` continues it).
        preset: config preset (compact, paper); see ``stereopatch presets`` and docs/fidelity.md.
        variant: perception: stereopatch or one of the paper's controls.
        head: act (ACT, CVAE transformer) or dp (Diffusion Policy, 1-D UNet).
        steps: optimisation steps (default: the preset's recipe, compact 10000, paper 80000).
        batch_size: samples per step, over all processes (default: the preset's recipe, 32).
        lr: peak learning rate (linear warm-up, cosine decay to 10%).
        seed: seeds weights, sampling, noise and the train/validation split.
        name: policy name stored in its config (default: <variant>_<head>).
        resume: continue the run in ``out`` from its last checkpoint.
        cache: cache frozen features on disk (``--no-cache`` computes them on the fly).
        cache_dir: feature-cache root (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features).
        val_fraction: fraction of episodes held out for the validation loss.
        ckpt_every: steps between checkpoints.
        val_every: steps between validation-loss evaluations.
        log_every: steps between train_log.jsonl lines.
        state_noise: std (robot units) of Gaussian noise added to the state input while training.
        state_dropout: probability of replacing a sample's state input by the dataset centre.
        chunk: predicted actions per inference (default: the preset's).
        dp_down_dims: DP UNet channel widths (default: the preset's), e.g. 256 512 1024.
        config: a config.json (PolicyConfig) to start from instead of the preset.
        threads: torch CPU threads (default: torch's choice; 1 is fastest on a busy machine).
        quiet: no progress bars.
        device: auto, cpu, cuda, cuda:N or mps (under torchrun: cuda means cuda:LOCAL_RANK).
        grid: patch grid rows cols of both encoders, e.g. 30 60 (the paper's grid sweep: 10 20, 20 40, 30 60).
        token_pool: average-pool the perception grid by this factor before the head (1 = every token).
        n_obs_steps: observation steps the head conditions on (DP only; ACT uses 1).
        n_action_steps: actions executed per chunk when not ensembling.
        dp_step_embed_dim: DP diffusion-step embedding width.
        dp_obs_encoder: DP observation readout: spatial_softmax (Chi et al.) or token_code.
        dp_keypoints: DP spatial-softmax keypoints per perception grid.
        dp_inference_steps: DDIM steps at inference.
        dp_clip_sample: clip DDIM's x0 estimate to [-1, 1] (needs minmax normalisation).
        act_d_model: ACT transformer width.
        act_nheads: ACT attention heads.
        act_enc_layers: ACT encoder layers.
        act_dec_layers: ACT decoder layers (the paper: 7).
        act_ffn_dim: ACT feed-forward width.
        fusion_width: StereoPatch fusion width C.
        fusion_bias_slope: start the offset-bias tables at -slope * |offset| (a locality prior; default 0: zeros, the paper's recipe).
        dinov3: local DINOv3 model directory (paper preset's RGB encoder).
        defm: local DeFM .pth file (paper preset's depth encoder).
        compile: torch.compile the trainable forward (helps on GPUs; see docs/fidelity.md).
    """
    from stereopatch.core.device import resolve_device

    resolve_device(device)  # an unavailable device is refused before anything is read
    import torch

    from stereopatch.training.train import TRAIN_RECIPES, TrainConfig, train

    if threads:
        torch.set_num_threads(int(threads))
    if config:
        raw = json.loads(Path(config).read_text())
        cfg = from_dict(PolicyConfig, raw.get("policy", None) or raw)
        cfg = with_head(cfg, head, n_obs_steps=cfg.n_obs_steps if cfg.head == "dp" else 1)
    else:
        cfg = get_preset(preset, head=head)
    cfg = resolve_cli_config(cfg, variant=variant, name=name, chunk=chunk, grid=grid, token_pool=token_pool,
                             n_obs_steps=n_obs_steps, n_action_steps=n_action_steps, dp_down_dims=dp_down_dims,
                             dp_step_embed_dim=dp_step_embed_dim, dp_obs_encoder=dp_obs_encoder,
                             dp_keypoints=dp_keypoints, dp_inference_steps=dp_inference_steps,
                             dp_clip_sample=dp_clip_sample, act_d_model=act_d_model, act_nheads=act_nheads,
                             act_enc_layers=act_enc_layers, act_dec_layers=act_dec_layers, act_ffn_dim=act_ffn_dim,
                             fusion_width=fusion_width, fusion_bias_slope=fusion_bias_slope, dinov3=dinov3,
                             defm=defm)
    recipe = TRAIN_RECIPES.get(preset, TRAIN_RECIPES["compact"])
    tc = TrainConfig(steps=int(steps or recipe["steps"]), batch_size=int(batch_size or recipe["batch_size"]), lr=lr,
                     seed=seed, use_cache=cache, val_fraction=val_fraction, ckpt_every=ckpt_every, val_every=val_every,
                     log_every=log_every, state_noise=state_noise, state_dropout=state_dropout)
    res = train(cfg, data, out, tc, resume=resume, cache_dir=cache_dir, progress=not quiet, device=device,
                compile=compile)
    if int(os.environ.get("RANK", "0") or 0) == 0:
        print(json.dumps({k: v for k, v in res.items() if k != "log"}))
    return 0


def resolve_cli_config(cfg: PolicyConfig, *, variant: str, name: str | None = None, chunk: int | None = None,
                       grid: tuple[int, int] | None = None, token_pool: int | None = None,
                       n_obs_steps: int | None = None, n_action_steps: int | None = None,
                       dp_down_dims: tuple[int, ...] | None = None, dp_step_embed_dim: int | None = None,
                       dp_obs_encoder: str | None = None, dp_keypoints: int | None = None,
                       dp_inference_steps: int | None = None, dp_clip_sample: bool | None = None,
                       act_d_model: int | None = None, act_nheads: int | None = None,
                       act_enc_layers: int | None = None, act_dec_layers: int | None = None,
                       act_ffn_dim: int | None = None, fusion_width: int | None = None,
                       fusion_bias_slope: float | None = None, dinov3: str | None = None,
                       defm: str | None = None) -> PolicyConfig:
    """The command line's overrides applied to ``cfg`` (None = keep); validated by building nothing:
    ``validate_config`` runs when the policy is built."""
    R = dataclasses.replace
    per = R(cfg.perception, variant=variant)
    if grid is not None:
        per = R(per, grid=(int(grid[0]), int(grid[1])))
    if fusion_width is not None:
        per = R(per, fusion=R(per.fusion, width=int(fusion_width)))
    if fusion_bias_slope is not None:
        per = R(per, fusion=R(per.fusion, bias_init_slope=float(fusion_bias_slope)))
    if dinov3 is not None:
        per = R(per, rgb=R(per.rgb, path=str(dinov3)))
    if defm is not None:
        per = R(per, depth=R(per.depth, path=str(defm)))
    act, dp = cfg.act, cfg.dp
    act_over = {k: v for k, v in dict(d_model=act_d_model, nheads=act_nheads, enc_layers=act_enc_layers,
                                      dec_layers=act_dec_layers, ffn_dim=act_ffn_dim, token_pool=token_pool).items()
                if v is not None}
    dp_over = {k: v for k, v in dict(step_embed_dim=dp_step_embed_dim, obs_encoder=dp_obs_encoder,
                                     keypoints=dp_keypoints, inference_steps=dp_inference_steps,
                                     clip_sample=dp_clip_sample, token_pool=token_pool).items() if v is not None}
    if dp_down_dims:
        dp_over["down_dims"] = tuple(int(d) for d in dp_down_dims)
    over: dict[str, Any] = {"perception": per, "act": R(act, **act_over), "dp": R(dp, **dp_over),
                            "name": name or f"{variant}_{cfg.head}"}
    if chunk is not None:
        over["chunk"] = int(chunk)
        over["n_action_steps"] = min(cfg.n_action_steps, int(chunk))
    if n_action_steps is not None:
        over["n_action_steps"] = int(n_action_steps)
    if n_obs_steps is not None:
        if cfg.head == "act" and int(n_obs_steps) != 1:
            raise ValueError("--n-obs-steps: ACT conditions on the current observation only (1 step); "
                             "use --head dp for several steps")
        over["n_obs_steps"] = int(n_obs_steps)
    return R(cfg, **over)
