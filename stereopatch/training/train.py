"""Behaviour-cloning training of a StereoPatch policy (or a control) on native episodes.

The encoders are frozen, so by default their features are computed once per episode through the
on-disk ``FeatureCache`` and training touches only projections, fusion, wrist encoder and head.
``--no-cache`` computes the same features on the fly (same numbers, same RNG use: the loss curve
is identical for the same seed; a test checks it).

Run layout (``--out DIR``)::

    DIR/model.safetensors, config.json, stats.json   the final (or latest) policy checkpoint
    DIR/train_state.safetensors, train_state.json     optimizer + RNG state for --resume
    DIR/train_log.jsonl                               one JSON line per logged step
    DIR/ckpt_<step>/                                  periodic policy checkpoints (the last few kept)

Checkpoints and training state are written to a temporary name and renamed, so a crash never
leaves a half-written one; ``--resume`` continues the same run bit for bit.

Devices: ``--device auto|cpu|cuda[:N]|mps`` (``stereopatch.core.device``). Host batches bound for a GPU
go through pinned memory; the frozen ViT encoders run under bfloat16 autocast on CUDA (the feature
cache keys on that precision). Several GPUs (or CPU processes): start the same command under
``torchrun --nproc-per-node N -m stereopatch.cli train ...``; ``--train.batch-size`` is then the global
batch, split evenly over the processes, and the run matches a single process at that batch
(``stereopatch.core.distributed``). ``TrainConfig`` (the run's settings) and ``TRAIN_RECIPES`` (each
preset's steps and batch size; the paper's: 80k steps at batch 32) live in ``stereopatch.core.config``
beside the policy configs and are re-exported here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stereopatch.core.config import TRAIN_RECIPES, PolicyConfig, TrainConfig, to_dict, train_preset

TRAIN_STATE_VERSION = 1

__all__ = ["TRAIN_RECIPES", "TrainConfig", "train", "train_preset", "EpisodeData", "split_episodes", "validation_loss",
           "save_train_state", "load_train_state"]


# ----------------------------------------------------------------------------------------------
# data


class EpisodeData:
    """All frames of a set of episodes in memory: per-episode state, action, wrist and either cached
    frozen features or (uncached) the raw images, plus the sample index (episode, t)."""

    def __init__(self, episodes: list, policy, cache_root: str | None, use_cache: bool, progress: bool = True):
        from tqdm import tqdm

        from stereopatch.data.cache import FeatureCache

        self.policy = policy
        self.use_cache = use_cache
        self.eps: list[dict[str, Any]] = []
        cache = FeatureCache(cache_root, policy.perception, device=policy.device) if (use_cache and cache_root) else None
        for ep in tqdm(episodes, desc="loading episodes" + (" + features" if cache else ""), disable=not progress):
            if len(ep) < 2:
                continue
            d = {"name": ep.name, "state": ep.array("state").astype(np.float32),
                 "action": ep.array("action").astype(np.float32), "wrist": ep.array("wrist")}
            if use_cache:
                d["feats"] = cache.get(ep) if cache else _features(policy, ep)
            else:
                d["rgb"] = ep.array("rgb")
                d["depth"] = ep.array("depth").astype(np.float32)
            self.eps.append(d)
        if not self.eps:
            raise ValueError("no usable episodes (each needs at least 2 frames)")
        self.index = np.array([(e, t) for e, d in enumerate(self.eps) for t in range(len(d["state"]))])
        self.cache_stats = cache.stats if cache else None

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, rows: np.ndarray, device: torch.device | None = None) -> dict[str, Any]:
        """Samples -> tensors on ``device`` (default: the policy's; pinned host memory on the way to a
        GPU): feats/images of the n_obs_steps observation steps (B, T_o, ...), wrist, state, target
        actions (B, horizon, A) padded with the last action + mask."""
        from stereopatch.core.device import to_device

        dev = self.policy.device if device is None else device
        p = self.policy
        T_o, H, off = p.n_obs_steps, p.horizon, p.action_offset
        obs_t, act_t, mask = [], [], []
        for e, t in self.index[rows]:
            n = len(self.eps[e]["state"])
            obs_t.append([(e, max(0, t - T_o + 1 + k)) for k in range(T_o)])
            ts = np.arange(t - off, t - off + H)
            m = (ts >= 0) & (ts < n)
            act_t.append((e, np.clip(ts, 0, n - 1)))
            mask.append(m)

        def gather(key, idx_list):
            return np.stack([np.stack([self.eps[e][key][t] for e, t in steps]) for steps in idx_list])

        out: dict[str, Any] = {
            "wrist": torch.from_numpy(gather("wrist", obs_t)),  # (B, T_o, h, w, 3)
            "state": torch.from_numpy(gather("state", obs_t)),  # (B, T_o, S)
            "actions": torch.from_numpy(np.stack([self.eps[e]["action"][ts] for e, ts in act_t])),  # (B, H, A)
            "mask": torch.from_numpy(np.stack(mask)),  # (B, H)
        }
        if self.use_cache:
            keys = self.eps[0]["feats"].keys()
            out["feats"] = {k: torch.from_numpy(np.stack([np.stack([self.eps[e]["feats"][k][t] for e, t in steps])
                                                          for steps in obs_t])) for k in keys}
            return to_device(out, dev)
        out = to_device(out, dev)
        rgb = to_device(torch.from_numpy(gather("rgb", obs_t)), dev)  # (B, T_o, H, W, 3)
        depth = to_device(torch.from_numpy(gather("depth", obs_t)), dev)
        B = rgb.shape[0]
        f = p.features(rgb.flatten(0, 1), depth.flatten(0, 1))
        out["feats"] = {k: v.reshape(B, T_o, *v.shape[1:]) for k, v in f.items()}
        return out


def _features(policy, ep) -> dict[str, np.ndarray]:
    from stereopatch.data.cache import compute_episode_features

    return compute_episode_features(policy.perception, ep)


def split_episodes(paths: list[Path], val_fraction: float, seed: int) -> tuple[list[Path], list[Path]]:
    """Hold out ``val_fraction`` of the episodes (at least one when there are >= 5) for validation."""
    rng = np.random.default_rng(seed + 12345)
    order = list(rng.permutation(len(paths)))
    n_val = int(round(val_fraction * len(paths)))
    if val_fraction > 0 and len(paths) >= 5:
        n_val = max(1, n_val)
    val = sorted(paths[i] for i in order[:n_val])
    train = sorted(paths[i] for i in order[n_val:])
    return train, val


# ----------------------------------------------------------------------------------------------
# state saving


def _lr_at(step: int, tc: TrainConfig) -> float:
    if step < tc.warmup:
        return tc.lr * (step + 1) / tc.warmup
    frac = (step - tc.warmup) / max(1, tc.steps - tc.warmup)
    return tc.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def _atomic_dir(final: Path, write) -> None:
    tmp = final.with_name(final.name + f".tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    write(tmp)
    old = final.with_name(final.name + ".old")
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        final.rename(old)
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)


def save_train_state(out: Path, step: int, opt: torch.optim.Optimizer, rng: np.random.Generator,
                     gen: torch.Generator, tc: TrainConfig, extra: dict[str, Any]) -> None:
    """Optimizer moments + RNG states as safetensors + JSON (no pickle), written atomically."""
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {"rng.torch_global": torch.get_rng_state(), "rng.torch_gen": gen.get_state()}
    for i, prm in enumerate(opt.param_groups[0]["params"]):
        st = opt.state.get(prm, {})
        for k, v in st.items():
            tensors[f"opt.{i}.{k}"] = v.detach().clone() if torch.is_tensor(v) else torch.tensor(v)
    meta = {"version": TRAIN_STATE_VERSION, "step": step, "numpy_rng": rng.bit_generator.state,
            "train_config": dataclasses.asdict(tc), **extra}
    tmp_t = out / f"train_state.safetensors.tmp{os.getpid()}"
    save_file(tensors, str(tmp_t))
    tmp_j = out / f"train_state.json.tmp{os.getpid()}"
    tmp_j.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_t, out / "train_state.safetensors")
    os.replace(tmp_j, out / "train_state.json")


def load_train_state(out: Path, opt: torch.optim.Optimizer, rng: np.random.Generator,
                     gen: torch.Generator) -> dict[str, Any]:
    from safetensors.torch import load_file

    meta = json.loads((out / "train_state.json").read_text())
    if meta.get("version") != TRAIN_STATE_VERSION:
        raise ValueError(f"{out}/train_state.json: unknown training-state version {meta.get('version')!r}")
    tensors = load_file(str(out / "train_state.safetensors"))
    torch.set_rng_state(tensors.pop("rng.torch_global"))
    gen.set_state(tensors.pop("rng.torch_gen"))
    rng.bit_generator.state = meta["numpy_rng"]
    params = opt.param_groups[0]["params"]
    for key, v in tensors.items():
        _, i, name = key.split(".", 2)
        opt.state[params[int(i)]][name] = v
    return meta


# ----------------------------------------------------------------------------------------------
# the loop


class _LossModule(torch.nn.Module):
    """``policy.loss`` as a module's forward, so that DistributedDataParallel (which synchronises
    gradients around ``forward``) can wrap it; the policy's parameters are its parameters."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, feats, wrist, state, actions, mask, noise, valid_steps):
        return self.policy.loss(feats, wrist, state, actions, action_mask=mask, noise=noise, valid_steps=valid_steps)


def _slice_noise(noise: dict[str, torch.Tensor], sl: slice, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v[sl].to(device) for k, v in noise.items()}


def train(policy_cfg: PolicyConfig, data: list[str], out: str, tc: TrainConfig, *, resume: bool = False,
          cache_dir: str | None = None, progress: bool = True, stop_at: int | None = None,
          device: str | torch.device | None = "cpu", compile: bool = False) -> dict[str, Any]:  # noqa: A002
    """Train a policy; returns ``{"step", "loss", "val_loss", "log": [...], ...}``. See module docstring.

    ``stop_at`` ends this call after that many steps (with a checkpoint), as if the run had been
    interrupted there; ``resume=True`` later continues it exactly. ``device``: ``auto``, ``cpu``,
    ``cuda[:N]``, ``mps`` (checked first: an unavailable one raises ``DeviceError``); under ``torchrun``
    each process takes ``cuda:LOCAL_RANK``. ``compile``: ``torch.compile`` the trainable forward
    (measure first: ``bench/paper_preset.py``)."""
    from stereopatch.core.device import local_device, resolve_device
    from stereopatch.core.distributed import from_env

    base = resolve_device(device)  # refuse an unavailable device before any work
    dist = from_env(base.type)
    try:
        dev = local_device(None if device is None else str(device), dist.local_rank if dist.enabled else None)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        return _train(policy_cfg, data, out, tc, resume=resume, cache_dir=cache_dir, progress=progress,
                      stop_at=stop_at, dev=dev, dist=dist, compile=compile)
    finally:
        dist.close()


def _train(policy_cfg: PolicyConfig, data: list[str], out: str, tc: TrainConfig, *, resume: bool,
           cache_dir: str | None, progress: bool, stop_at: int | None, dev: torch.device, dist,
           compile: bool) -> dict[str, Any]:  # noqa: A002
    """The run, in named steps: the episodes split, the policy built (or resumed), the data loaded,
    the optimizer and RNGs set (or restored), run.json written, then the loop."""
    from tqdm import tqdm

    from stereopatch.checkpoint.store import save_policy
    from stereopatch.data.cache import default_cache_dir
    from stereopatch.data.episode import open_episode

    main = dist.main
    out_p = Path(out)
    train_paths, val_paths = split_episodes(sorted(_episode_paths(data)), tc.val_fraction, tc.seed)
    train_eps = [open_episode(p) for p in train_paths]
    val_eps = [open_episode(p) for p in val_paths]
    shard = dist.shard(tc.batch_size)  # also checks that the batch divides over the processes
    policy = _open_policy(policy_cfg, out_p, resume, train_eps, tc).to(dev)
    policy_cfg = policy.cfg if resume else policy_cfg
    dist.barrier()  # every process has checked the run folder before the main one writes into it
    if main:
        out_p.mkdir(parents=True, exist_ok=True)
    show = progress and main
    train_data, val_data = _load_data(train_eps, val_eps, policy, cache_dir or str(default_cache_dir()), tc, dist,
                                      show)
    params = policy.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    rng = np.random.default_rng(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    torch.manual_seed(tc.seed)
    step, log = _restore(out_p, opt, rng, gen, main) if resume else (0, [])
    if main:
        _write_run_json(out_p, policy_cfg, tc, data, len(train_eps), len(val_eps), dev, dist.world)
    loss_mod = _loss_module(policy, dist, dev, compile)
    bar = tqdm(total=tc.steps, initial=step, desc=f"train {policy_cfg.name}", disable=not show, unit="step")
    t_last, n_last = time.perf_counter(), step
    loss_ema = None
    log_f = open(out_p / "train_log.jsonl", "a") if main else None
    try:
        policy.train()
        end = tc.steps if stop_at is None else min(tc.steps, int(stop_at))
        while step < end:
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, tc)
            vals, gnorm = _step(policy, loss_mod, opt, params, train_data, rng, gen, shard, tc, dist, dev)
            step += 1
            lv = vals["loss"]
            loss_ema = lv if loss_ema is None else 0.95 * loss_ema + 0.05 * lv
            bar.update(1)
            if step % tc.log_every == 0 or step == tc.steps:
                now = time.perf_counter()
                rec = {"step": step, "loss": lv, "lr": _lr_at(step - 1, tc), "grad_norm": gnorm,
                       "steps_per_s": (step - n_last) / max(1e-9, now - t_last),
                       **{k: v for k, v in vals.items() if k != "loss"}}
                t_last, n_last = now, step
                if val_data is not None and (step % tc.val_every == 0 or step == tc.steps):
                    rec["val_loss"] = validation_loss(policy, val_data, tc)
                    policy.train()
                log.append(rec)
                if log_f is not None:
                    log_f.write(json.dumps(rec) + "\n")
                    log_f.flush()
                bar.set_postfix(loss=f"{loss_ema:.4f}", **({"val": f"{rec['val_loss']:.4f}"} if "val_loss" in rec else {}),
                                rate=f"{rec['steps_per_s']:.1f}/s")
            if main and (step % tc.ckpt_every == 0 or step == end):
                _save_all(policy, out_p, step, opt, rng, gen, tc, save_policy)
    finally:
        if log_f is not None:
            log_f.close()
        bar.close()
    dist.barrier()  # the last checkpoint is complete before any process returns
    val = [r["val_loss"] for r in log if "val_loss" in r]
    return {"step": step, "loss": log[-1]["loss"] if log else None, "val_loss": val[-1] if val else None,
            "log": log, "cache": train_data.cache_stats, "out": str(out_p), "device": str(dev),
            "processes": dist.world}


def _episode_paths(data: list[str]) -> list[Path]:
    """Every episode under the data folders; a folder without any is refused."""
    from stereopatch.data.episode import list_episodes

    paths: list[Path] = []
    for d in data:
        found = list_episodes(d)
        if not found:
            raise FileNotFoundError(f"no episodes under {d!r}")
        paths += found
    return paths


def _open_policy(policy_cfg: PolicyConfig, out_p: Path, resume: bool, train_eps: list, tc: TrainConfig):
    """The policy to train: the run's checkpoint when resuming, else a new one (normalised by the
    training episodes' statistics) in an empty run folder."""
    from stereopatch.checkpoint.store import load_policy
    from stereopatch.core.normalize import NormStats
    from stereopatch.model.policy import build_policy

    if resume:
        if not (out_p / "train_state.json").exists():
            raise FileNotFoundError(f"--resume: {out_p}/train_state.json not found (nothing to resume)")
        return load_policy(out_p)
    if out_p.exists() and any(out_p.iterdir()):
        raise FileExistsError(f"{out_p} is not empty; use --resume to continue that run or pick another --out")
    states = np.concatenate([e.array("state") for e in train_eps])
    actions = np.concatenate([e.array("action") for e in train_eps])
    _check_widths(policy_cfg, states, actions)
    return build_policy(policy_cfg, NormStats.from_arrays(states, actions), seed=tc.seed)


def _check_widths(policy_cfg: PolicyConfig, states: np.ndarray, actions: np.ndarray) -> None:
    """The episodes' state and action widths are the policy's (else one line naming the flag to set,
    not a matrix-shape error from the first batch)."""
    from stereopatch.core.validation import DataError

    for what, arr, want, flag in (("state", states, policy_cfg.state_dim, "--state-dim"),
                                  ("action", actions, policy_cfg.action_dim, "--action-dim")):
        width = int(arr.shape[1]) if arr.ndim == 2 else None
        if width != want:
            raise DataError(f"the training episodes' {what} is {width if width is not None else arr.shape} wide but "
                            f"the policy's {what}_dim is {want}: pass {flag} {width} (or train on episodes of "
                            f"width {want})")


def _load_data(train_eps: list, val_eps: list, policy, cache_root: str, tc: TrainConfig, dist,
               show: bool) -> tuple[EpisodeData, EpisodeData | None]:
    """The training (and, on the main process, validation) data; the main process fills the feature
    cache, the others then read it."""
    if dist.main:
        train_data = EpisodeData(train_eps, policy, cache_root, tc.use_cache, show)
        val_data = EpisodeData(val_eps, policy, cache_root, tc.use_cache, show) if val_eps else None
    dist.barrier()
    if not dist.main:
        train_data = EpisodeData(train_eps, policy, cache_root, tc.use_cache, False)
        val_data = None  # validation runs on the main process only
    return train_data, val_data


def _restore(out_p: Path, opt, rng, gen, main: bool) -> tuple[int, list[dict[str, Any]]]:
    """A resumed run's step and log: optimizer and RNG states restored, the log cut back to that step
    (the main process rewrites train_log.jsonl so)."""
    meta = load_train_state(out_p, opt, rng, gen)
    step = int(meta["step"])
    log: list[dict[str, Any]] = []
    log_path = out_p / "train_log.jsonl"
    if log_path.exists():
        log = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()
               and json.loads(line)["step"] <= step]
        if main:
            log_path.write_text("".join(json.dumps(r) + "\n" for r in log))
    return step, log


def _write_run_json(out_p: Path, policy_cfg: PolicyConfig, tc: TrainConfig, data: list[str], n_train: int,
                    n_val: int, dev: torch.device, world: int) -> None:
    from stereopatch.evaluation.results import relative_path

    # the data folders relative to run.json: the run folder moves between machines whole
    (out_p / "run.json").write_text(json.dumps({
        "policy": to_dict(policy_cfg), "train": dataclasses.asdict(tc),
        "data": [relative_path(d, out_p / "run.json") for d in data],
        "train_episodes": n_train, "val_episodes": n_val, "device": str(dev),
        "processes": world}, indent=1))


def _loss_module(policy, dist, dev: torch.device, compile: bool) -> torch.nn.Module:  # noqa: A002
    """The loss as a module: wrapped in DistributedDataParallel when several processes train,
    compiled when asked."""
    loss_mod: torch.nn.Module = _LossModule(policy)
    if dist.enabled:
        from torch.nn.parallel import DistributedDataParallel

        import inspect

        # nothing here keeps rank-local buffers in sync-worthy state (no batch norm): skip the syncs
        no_sync = ({"forward_sync_buffers": False} if "forward_sync_buffers" in
                   inspect.signature(DistributedDataParallel.__init__).parameters else {"broadcast_buffers": False})
        loss_mod = DistributedDataParallel(loss_mod, device_ids=[dev] if dev.type == "cuda" else None, **no_sync)
    if compile:
        loss_mod = torch.compile(loss_mod)
    return loss_mod


def _step(policy, loss_mod, opt, params, train_data: EpisodeData, rng, gen, shard: slice, tc: TrainConfig, dist,
          dev: torch.device) -> tuple[dict[str, float], float]:
    """One optimisation step (the learning rate already set); returns the losses averaged over the
    processes and the gradient norm before clipping."""
    # every process draws the whole batch and its noise (same seeds) and trains on its slice
    rows = rng.integers(0, len(train_data), tc.batch_size)
    b = train_data.batch(rows[shard], dev)
    state = b["state"]
    if tc.state_noise > 0:
        state = state + tc.state_noise * torch.randn((tc.batch_size, *state.shape[1:]), generator=gen)[shard].to(dev)
    if tc.state_dropout > 0:
        keep = (torch.rand(tc.batch_size, generator=gen) >= tc.state_dropout).float()[shard].to(dev)
        centre = torch.as_tensor(policy.stats.state.mean, dtype=state.dtype, device=dev)
        state = keep[:, None, None] * state + (1 - keep[:, None, None]) * centre
    noise = _slice_noise(policy.loss_noise(tc.batch_size, gen), shard, dev)
    valid = dist.all_sum(float(b["mask"].sum()), dev) / dist.world
    # a tensor, not a Python float: torch.compile would specialise on each value (a recompile per step)
    valid = torch.tensor(valid, dtype=torch.float32, device=dev)
    losses = loss_mod(b["feats"], b["wrist"], state, b["actions"], b["mask"], noise, valid)
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    gnorm = float(torch.nn.utils.clip_grad_norm_(params, tc.grad_clip))
    opt.step()
    if policy.has_ema:
        policy.ema_update()
    return dist.all_mean({k: float(v.detach()) for k, v in losses.items()}, dev), gnorm


def _save_all(policy, out_p: Path, step: int, opt, rng, gen, tc: TrainConfig, save_policy) -> None:
    ck = out_p / f"ckpt_{step:07d}"
    _atomic_dir(ck, lambda d: save_policy(policy, d))
    old = sorted(out_p.glob("ckpt_*[0-9]"))
    for p in old[:-tc.keep_ckpts] if tc.keep_ckpts > 0 else old:
        shutil.rmtree(p, ignore_errors=True)
    # the run folder itself is the latest policy checkpoint
    tmp = out_p / f".latest.tmp{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_policy(policy, tmp)
    for f in tmp.iterdir():
        os.replace(f, out_p / f.name)
    tmp.rmdir()
    save_train_state(out_p, step, opt, rng, gen, tc, {"checkpoint": ck.name})


@torch.no_grad()
def validation_loss(policy, data: EpisodeData, tc: TrainConfig, max_batches: int = 8) -> float:
    """Mean loss over a fixed subset of held-out samples (eval mode, fixed noise)."""
    policy.eval()
    g = torch.Generator().manual_seed(1234)
    rows = np.random.default_rng(1234).permutation(len(data))[: max_batches * tc.batch_size]
    tot, n = 0.0, 0
    for s in range(0, len(rows), tc.batch_size):
        b = data.batch(rows[s:s + tc.batch_size])
        noise = {k: v.to(policy.device) for k, v in policy.loss_noise(len(rows[s:s + tc.batch_size]), g).items()}
        lv = float(policy.loss(b["feats"], b["wrist"], b["state"], b["actions"], action_mask=b["mask"],
                               noise=noise)["loss"].detach())
        tot += lv * len(rows[s:s + tc.batch_size])
        n += len(rows[s:s + tc.batch_size])
    return tot / max(1, n)
