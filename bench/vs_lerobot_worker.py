"""The LeRobot side of ``bench/vs_lerobot.py``: run by the LeRobot venv's interpreter, it builds
LeRobot's own ACT (and with ``--dp`` its Diffusion Policy) at its defaults and times its own code, on
request, one JSON line per request.

    .venv-lerobot/bin/python bench/vs_lerobot_worker.py [--threads 1] [--device cpu|cuda] [--dp]

stdin, one JSON object a line: ``{"what": "head" | "whole" | "dp", "reps": N, "warmup": W}``;
stdout: ``{"what": ..., "ms": [N wall-clock milliseconds], "cpu_ms": [the same calls' CPU time of this
thread, ms]}``. The first line written is
``{"ready": true, ...}`` with the versions and parameter counts.

- ``whole``: ``ACTPolicy.predict_action_chunk`` (LeRobot's batch-1 inference entry, under its own
  ``torch.no_grad``) on one 480x640 camera and a 14-dim state: ResNet-18 backbone (no pretrained
  weights: ``pretrained_backbone_weights=None``, random initialisation, same cost), the transformer
  over 2 + 15 x 20 = 302 memory tokens, 100-step chunk;
- ``head``: the transformer alone, as ``ACT.forward`` calls it: ``model.encoder`` over 302 random
  tokens with their positional embeddings, ``model.decoder`` from zeros with the learned query
  embeddings, ``model.action_head``; under ``torch.no_grad`` (what ``predict_action_chunk`` uses);
- ``dp`` (with ``--dp``): ``DiffusionPolicy`` at LeRobot's defaults (``DiffusionConfig()``: ResNet-18
  with group norm and 32 spatial-softmax keypoints, no crop, UNet 512/1024/2048, DDPM with 100
  inference steps, n_obs_steps 2, horizon 16, n_action_steps 8) on the same camera and state:
  ``reset`` then ``select_action``, the step at which LeRobot samples a chunk (the queue filled with
  the observation, the whole sampler run).

This file never imports the project (the LeRobot venv does not have it installed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def diffusion(device: str, input_features, output_features, batch):
    """LeRobot's Diffusion Policy at its defaults, its timed call and what it is."""
    import torch
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(device=device, input_features=input_features, output_features=output_features)
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval().to(torch.device(device))

    def call():
        policy.reset()
        return policy.select_action(dict(batch))

    steps = cfg.num_inference_steps or cfg.num_train_timesteps
    return call, {"params": sum(p.numel() for p in policy.parameters()), "inference_steps": steps,
                  "scheduler": cfg.noise_scheduler_type, "n_obs_steps": cfg.n_obs_steps, "horizon": cfg.horizon,
                  "n_action_steps": cfg.n_action_steps, "down_dims": list(cfg.down_dims),
                  "crop_shape": None if cfg.crop_shape is None else list(cfg.crop_shape)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dp", action="store_true", help="build LeRobot's Diffusion Policy too (request 'dp')")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    import logging

    logging.disable(logging.WARNING)  # "No accelerated backend detected" on a CPU machine
    import lerobot
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    state_dim = action_dim = 14
    dev = torch.device(a.device)
    cfg = ACTConfig(device=a.device, pretrained_backbone_weights=None,
                    input_features={"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
                                    "observation.images.top": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 480, 640))},
                    output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))})
    torch.manual_seed(0)
    policy = ACTPolicy(cfg).eval().to(dev)
    m = policy.model
    batch = {"observation.state": torch.randn(1, state_dim, device=dev),
             "observation.images.top": torch.rand(1, 3, 480, 640, device=dev)}
    n_mem = 2 + 15 * 20  # latent, state, 15 x 20 ResNet-18 cells of a 480 x 640 image
    tokens = torch.randn(n_mem, 1, cfg.dim_model, device=dev)
    pos = torch.randn(n_mem, 1, cfg.dim_model, device=dev) * 0.1

    @torch.no_grad()
    def head():
        enc = m.encoder(tokens, pos_embed=pos)
        dec_in = torch.zeros((cfg.chunk_size, 1, cfg.dim_model), dtype=pos.dtype, device=dev)
        dec = m.decoder(dec_in, enc, encoder_pos_embed=pos, decoder_pos_embed=m.decoder_pos_embed.weight.unsqueeze(1))
        return m.action_head(dec.transpose(0, 1))

    def whole():
        return policy.predict_action_chunk(batch)

    fns = {"head": head, "whole": whole}
    n_head = sum(p.numel() for mod in (m.encoder, m.decoder, m.action_head, m.decoder_pos_embed) for p in mod.parameters())
    info = {"ready": True, "lerobot": lerobot.__version__, "torch": torch.__version__,
            "threads": torch.get_num_threads(), "whole_params": sum(p.numel() for p in policy.parameters()),
            "head_params": n_head, "chunk": cfg.chunk_size, "d_model": cfg.dim_model,
            "memory_tokens": n_mem, "out_shape": list(whole().shape)}
    if a.dp:
        fns["dp"], info["dp"] = diffusion(a.device, cfg.input_features, cfg.output_features, batch)
    print(json.dumps(info), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        f = fns[req["what"]]
        for _ in range(int(req.get("warmup", 1))):
            f()
        ms, cpu = [], []
        for _ in range(int(req["reps"])):
            c, t = time.thread_time(), time.perf_counter()
            f()
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            ms.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.thread_time() - c) * 1e3)
        print(json.dumps({"what": req["what"], "ms": ms, "cpu_ms": cpu}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
