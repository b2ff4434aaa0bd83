"""Run by .venv-lerobot's python (tests/lerobot/test_lerobot_policies.py, bench/remote_policy.py): tiny
LeRobot ACT and Diffusion Policy built with LeRobot's own classes and processors, saved as
``pretrained_model`` folders, with LeRobot's own answers on fixed observations. Prints one JSON line.

    python tests/lerobot/lerobot_tiny.py build KIND OUT   # KIND: act | diffusion
        OUT/pretrained_model (the checkpoint) and OUT/reference.npz: the observations (``obs.I.*``,
        ``roll.T.*``) and what LeRobot itself returns for them: ``select.I`` (the first
        n_action_steps actions of ``select_action`` after a reset; DP after ``torch.manual_seed(7)``),
        ACT: ``mha_avg.NAME`` (each nn.MultiheadAttention called with ``average_attn_weights=True``
        on obs 0), ``rollout`` (``select_action`` step by step over the ``roll`` observations) and
        ``rollout_ensemble`` (the same with LeRobot's temporal ensembler, k = 0.01);
        DP: ``keypoints.KEY`` (the spatial softmax's own output for obs 0, normalised x, y) and
        ``rollout`` (``select_action`` step by step over the ``roll`` observations, n_obs_steps = 2,
        with ``torch.manual_seed(rollout_seeds[k])`` before the k-th chunk's step: the seeds the
        project's chunk executor draws for episode seed 0).
    python tests/lerobot/lerobot_tiny.py check KIND OUT   # the in-process checks of the adapter (JSON)
    python tests/lerobot/lerobot_tiny.py all KIND OUT     # both, in one process (one LeRobot import)

The references use the policy and processors built here, never the server package's loader; the
depth image is the export's quantiser (``stereopatch_policy_server.lerobot.depth_to_image``), as a
LeRobot dataset exported by the project holds it, with the quantiser settings of the dataset's
``meta/info.json`` (written beside, named by ``train_config.json``, as ``lerobot-train`` leaves them).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

torch.set_num_threads(1)

# scene image, wrist image (LEROBOT_TINY_SHAPES="H,W,WH" builds another size, e.g. a simulator's)
H, W, WH = (int(x) for x in os.environ.get("LEROBOT_TINY_SHAPES", "64,96,32").split(","))
STATE, ACTION = 4, 4
N_OBS, N_ROLL, SEED = 3, 12, 7
EPISODE_SEED = 0  # the served DP rollout's episode seed (PolicyController.reset(seed=0))
STATE_NAMES, ACTION_NAMES = ["x", "y", "z", "opening"], ["x", "y", "z", "gripper"]  # the simulator's
# the depth image's quantiser as the training dataset's meta/info.json declares it (not the defaults)
DEPTH_Q = {"profile": "lerobot-0.4", "bits": 8, "depth_min": 0.05, "depth_max": 4.0, "shift": 1.0, "use_log": True}


def features(kind: str):
    """ACT: scene RGB, its depth image and a smaller wrist view; DP (one image shape for every camera
    in LeRobot): scene RGB and its depth image."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    inp = {"observation.images.rgb": PolicyFeature(FeatureType.VISUAL, (3, H, W)),
           "observation.images.depth": PolicyFeature(FeatureType.VISUAL, (3, H, W))}
    if kind == "act":
        inp["observation.images.wrist"] = PolicyFeature(FeatureType.VISUAL, (3, WH, WH))
    inp["observation.state"] = PolicyFeature(FeatureType.STATE, (STATE,))
    return inp, {"action": PolicyFeature(FeatureType.ACTION, (ACTION,))}


def stats():
    g = torch.Generator().manual_seed(1)
    s = {k: {"mean": torch.rand(3, 1, 1, generator=g) * 0.2 + 0.4, "std": torch.rand(3, 1, 1, generator=g) * 0.1 + 0.2,
             "min": torch.zeros(3, 1, 1), "max": torch.ones(3, 1, 1)}
         for k in ("observation.images.rgb", "observation.images.depth", "observation.images.wrist")}
    for k, n in (("observation.state", STATE), ("action", ACTION)):
        s[k] = {"mean": torch.randn(n, generator=g) * 0.1, "std": torch.rand(n, generator=g) * 0.2 + 0.1,
                "min": -torch.ones(n), "max": torch.ones(n)}
    return s


def make_policy(kind: str):
    inp, outp = features(kind)
    torch.manual_seed(0)
    if kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        cfg = ACTConfig(input_features=inp, output_features=outp, device="cpu", pretrained_backbone_weights=None,
                        dim_model=32, n_heads=4, dim_feedforward=64, n_encoder_layers=2, n_decoder_layers=2,
                        n_vae_encoder_layers=1, latent_dim=8, chunk_size=10, n_action_steps=5, dropout=0.0)
        policy = ACTPolicy(cfg)
    else:
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        cfg = DiffusionConfig(input_features=inp, output_features=outp, device="cpu", n_obs_steps=2, horizon=8,
                              n_action_steps=4, crop_shape=(48, 80), down_dims=(16, 32), kernel_size=3,
                              n_groups=4, diffusion_step_embed_dim=16, spatial_softmax_num_keypoints=8,
                              num_train_timesteps=10, use_group_norm=True)
        policy = DiffusionPolicy(cfg)
    with torch.no_grad():  # non-trivial weights: random, seeded
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return policy.eval()


def observations(n: int, seed: int = 5):
    rng = np.random.default_rng(seed)
    return [{"images": {"rgb": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                        "wrist": rng.integers(0, 256, (WH, WH, 3), dtype=np.uint8)},
             "depth": {"rgb": rng.uniform(0.3, 2.0, (H, W)).astype(np.float32)},
             "state": rng.normal(0, 0.2, STATE).astype(np.float32)} for _ in range(n)]


def flat(o, prefix):
    return {f"{prefix}.rgb": o["images"]["rgb"], f"{prefix}.wrist": o["images"]["wrist"],
            f"{prefix}.depth": o["depth"]["rgb"], f"{prefix}.state": o["state"]}


def lerobot_batch(policy, pre, o):
    """The observation as LeRobot's own eval loop feeds select_action (preprocess_observation + the
    policy's preprocessor); the depth image made by the export's quantiser (the dataset's settings)."""
    from lerobot.envs.utils import preprocess_observation

    from stereopatch_policy_server.lerobot import DEFAULT_DEPTH_IMAGE, depth_to_image

    q = {k: v for k, v in DEPTH_Q.items() if k in DEFAULT_DEPTH_IMAGE}
    pixels = {"rgb": o["images"]["rgb"][None], "depth": depth_to_image(o["depth"]["rgb"], q)[None]}
    if "observation.images.wrist" in policy.config.image_features:
        pixels["wrist"] = o["images"]["wrist"][None]
    return pre(preprocess_observation({"pixels": pixels, "agent_pos": o["state"][None]}))


def _select(policy, pre, post, o, n, seed=None):
    policy.reset()
    if seed is not None:
        torch.manual_seed(seed)
    return np.stack([post(policy.select_action(lerobot_batch(policy, pre, o))).numpy()[0] for _ in range(n)])


def _mha_averages(policy, pre, o) -> dict:
    """Each attention module of ACT's encoder and decoder, called again with LeRobot's inputs and
    ``need_weights=True, average_attn_weights=True`` during a plain forward pass: (Q, K) per module."""
    model, out, hooks = policy.model, {}, []
    mods = [(f"encoder.layers.{i}.self_attn", la.self_attn) for i, la in enumerate(model.encoder.layers)]
    mods += [(f"decoder.layers.{i}.multihead_attn", la.multihead_attn) for i, la in enumerate(model.decoder.layers)]
    names = ("query", "key", "value")

    def hook(name):
        def fn(mod, args, kwargs, output):
            kw = {**dict(zip(names, args)), **kwargs, "need_weights": True, "average_attn_weights": True}
            out[name] = mod(**kw)[1][0].detach().numpy()
        return fn

    busy = set()
    for name, m in mods:
        def guarded(mod, args, kwargs, output, name=name):
            if name not in busy:
                busy.add(name)
                try:
                    hook(name)(mod, args, kwargs, output)
                finally:
                    busy.discard(name)
        hooks.append(m.register_forward_hook(guarded, with_kwargs=True))
    try:
        policy.reset()
        with torch.no_grad():
            policy.predict_action_chunk(lerobot_batch(policy, pre, o))
    finally:
        for h in hooks:
            h.remove()
    return out


def _keypoints(policy, pre, o) -> dict:
    """DP: the spatial softmax's own output during select_action on ``o`` (the newest observation's rows)."""
    cfg, enc = policy.config, policy.diffusion.rgb_encoder
    keys = list(cfg.image_features)
    got = []
    encs = list(enc) if isinstance(enc, torch.nn.ModuleList) else [enc]
    hooks = [e.pool.register_forward_hook(lambda m, a, out: got.append(out.detach())) for e in encs]
    try:
        _select(policy, pre, lambda a: a, o, 1, seed=SEED)
    finally:
        for h in hooks:
            h.remove()
    if len(encs) > 1:  # one call per camera over (b s)
        return {k: got[i][-1].numpy() for i, k in enumerate(keys)}
    kp = got[0].reshape(1, cfg.n_obs_steps, len(keys), -1, 2)  # (b s n) rows
    return {k: kp[0, -1, i].numpy() for i, k in enumerate(keys)}


def executor_seeds(n: int, seed: int = EPISODE_SEED) -> list[int]:
    """The sampler seeds the project's chunk executor sends with its first ``n`` chunks for an episode
    seeded ``seed`` (stereopatch.core.executor: a torch Generator, one draw per chunk, as
    RemotePolicy.sample_noise draws them)."""
    g = torch.Generator().manual_seed(seed)
    return [int(torch.randint(0, 2 ** 62, (1,), generator=g).item()) for _ in range(n)]


def dp_rollout(policy, pre, post, roll, seeds) -> np.ndarray:
    """LeRobot's own rollout: reset, then select_action every step (observation queue of n_obs_steps,
    a chunk when the action queue is empty, after ``torch.manual_seed`` of that chunk's seed)."""
    policy.reset()
    n_exec, acts = int(policy.config.n_action_steps), []
    for t, o in enumerate(roll):
        if t % n_exec == 0:
            torch.manual_seed(seeds[t // n_exec])
        acts.append(post(policy.select_action(lerobot_batch(policy, pre, o))).numpy()[0])
    return np.stack(acts)


def build(kind: str, out: Path) -> dict:
    from lerobot.policies.factory import make_pre_post_processors

    policy = make_policy(kind)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats())
    folder = out / "pretrained_model"
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    # the training dataset's info, as lerobot-train leaves it reachable (train_config.json -> dataset.root)
    meta = out / "dataset" / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "info.json").write_text(json.dumps({"features": {
        "observation.state": {"dtype": "float32", "shape": [STATE], "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": [ACTION], "names": {"motors": ACTION_NAMES}},
        "observation.images.depth": {"dtype": "video", "shape": [H, W, 3], "info": {"stereopatch.depth_image": DEPTH_Q}}}}))
    (folder / "train_config.json").write_text(json.dumps({"dataset": {"root": str(out / "dataset")}}))
    obs, roll = observations(N_OBS), observations(N_ROLL, seed=100)
    n_exec = int(policy.config.n_action_steps)
    ref = {}
    for i, o in enumerate(obs):
        ref.update(flat(o, f"obs.{i}"))
        ref[f"select.{i}"] = _select(policy, pre, post, o, n_exec, seed=SEED if kind == "diffusion" else None)
    for t, o in enumerate(roll):
        ref.update(flat(o, f"roll.{t}"))
    if kind == "act":
        ref.update({f"mha_avg.{k}": v for k, v in _mha_averages(policy, pre, obs[0]).items()})
        policy.reset()
        ref["rollout"] = np.stack([post(policy.select_action(lerobot_batch(policy, pre, o))).numpy()[0] for o in roll])
        # the same weights with LeRobot's temporal ensembling (k = 0.01, a chunk every step)
        from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

        policy.config.n_action_steps, policy.config.temporal_ensemble_coeff = 1, 0.01
        policy.temporal_ensembler = ACTTemporalEnsembler(0.01, policy.config.chunk_size)
        policy.reset()
        ref["rollout_ensemble"] = np.stack([post(policy.select_action(lerobot_batch(policy, pre, o))).numpy()[0]
                                            for o in roll])
    else:
        ref.update({f"keypoints.{k}": v for k, v in _keypoints(policy, pre, obs[0]).items()})
        seeds = executor_seeds(-(-N_ROLL // n_exec))
        ref["rollout_seeds"] = np.asarray(seeds, np.int64)
        ref["rollout"] = dp_rollout(policy, pre, post, roll, seeds)
    np.savez(out / "reference.npz", **ref)
    return {"folder": str(folder), "files": sorted(f.name for f in folder.iterdir()), "n_action_steps": n_exec}


def check(kind: str, out: Path) -> dict:
    """What only runs in process: capture / saliency / profile interleaved with LeRobot's own
    select_action leave its action queue (and temporal ensembler) untouched; DP keypoints in pixels."""
    from stereopatch_policy_server.lerobot import load

    ad = load(str(out))
    pol, obs = ad.policy, observations(2)
    res: dict = {"kind": ad.kind, "capabilities": sorted(ad.capabilities)}

    def rollout(with_capture: bool) -> np.ndarray:
        pol.reset()
        acts = []
        for t, o in enumerate(observations(N_ROLL, seed=100)):
            if with_capture:
                ad.capture(o, seed=t, history=obs)
                ad.saliency(o, seed=t, history=obs[:1])
                if kind == "diffusion":
                    ad.keypoints(o)
            if kind == "diffusion":
                torch.manual_seed(1000 + t)
            acts.append(ad.post(pol.select_action(lerobot_batch(pol, ad.pre, o))).numpy()[0])
        return np.stack(acts)

    res["queue_rollout_max_abs_diff"] = float(np.abs(rollout(True) - rollout(False)).max())
    if kind == "act":
        from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

        pol.config.n_action_steps, pol.config.temporal_ensemble_coeff = 1, 0.01
        pol.temporal_ensembler = ACTTemporalEnsembler(0.01, pol.config.chunk_size)
        res["ensemble_rollout_max_abs_diff"] = float(np.abs(rollout(True) - rollout(False)).max())
    else:
        kp = ad.keypoints(obs[0])
        res["keypoints"] = {k: v.tolist() for k, v in kp.items()}
    res["profile"] = [s["name"] for s in ad.profile(obs[0], repeats=1)]
    return res


if __name__ == "__main__":
    cmd, kind, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    if cmd not in ("build", "check", "all"):
        sys.exit(f"unknown command {cmd!r} (build | check | all)")
    res = build(kind, out) if cmd in ("build", "all") else {}
    if cmd in ("check", "all"):
        res["check"] = check(kind, out)
    print(json.dumps(res))
