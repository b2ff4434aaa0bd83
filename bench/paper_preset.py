"""Benchmark of the paper preset end to end: head tokens, the viewer with and without the feature
cache, training steps/s with and without it, two data-parallel processes against one, and warm
batch-1 inference latency per stage against the paper's 30 Hz budget.

    .venv/bin/python bench/paper_preset.py [--quick] [--device auto|cpu|cuda[:N]|mps] [--threads N]
                                           [--dinov3 DIR] [--defm FILE] [--no-viewer] [--no-ddp] [--smoke]
                                           [--viewer-bf16] [--viewer-onednn] [--no-train]

Without ``--dinov3`` / ``--defm`` the encoders are the real architectures (DINOv3 ViT-S/16 at 640x320,
DeFM ViT-S/14 at 560x280) with random weights, built locally into a temporary folder (nothing is
downloaded): the costs are real, the features meaningless. The policy is the ``paper`` preset's ACT
(20x40 grid, ``token_pool = 1``: 800 StereoPatch tokens reach the head; 7 decoder layers), untrained.
Episodes are the first frames of two bundled ``stack_extract`` episodes (320x160 images, resized by
the encoders' preprocessing as any camera's would be).

What is measured (prints ONE JSON line):

- ``uncached_frame_change_ms_p50`` / ``_p95``: ``workbench serve`` on the policy, an empty feature
  cache; one headless websocket client (``workbench.viewer.wsclient.frame_change_ms``, as
  ``bench/app.py``) moves the frame slider to frames it has not shown and waits until the status line
  says every panel shows the frame (``ready t=<frame>``): the encoders, the fusion with capture and the
  head run for every frame. "Every panel" is every panel the user sees: the viewer opens on the Images
  tab (the headless client shows no other tab), so that tab's pictures, the 3-D scene (point cloud,
  predicted chunk, attention on the cloud) and the status line; the pictures of the hidden tabs
  (Attention maps, Saliency, Support, Compare) are drawn when their tab is shown, and the saliency
  backward runs only when a panel that shows saliency is drawn (``workbench/viewer/panel.py``);
- ``features_pass_s``: ``stereopatch features`` (``stereopatch.training.features.precompute``) over the second
  episode, on ``--device``: the one pass;
- ``cached_frame_change_ms_p50`` / ``_p95``: the same server and client on the second episode after
  that pass, again frames the viewer has not shown (its per-frame analysis cache holds none of
  them): the frozen features come from the disk cache, so only the trainable part runs. Goal: p95 <
  300 ms (``meets_300ms_p95``); ``cache_speedup`` = uncached p50 / cached p50. The second episode is
  longer (13 frames with ``--quick``, 21 without; the first keeps 7 / 16), so this walk has 12 (20)
  frame changes;
- ``viewer_frame_change_ms_p50`` / ``_p95``: that cached walk under the performance goal's name (a
  cached frame change at the paper preset, p95 < 150 ms at load 2: ``meets_150ms_p95``), with
  ``viewer_frame_changes`` and the 1-minute load average just before and after the walk
  (``viewer_frame_change_load_before`` / ``_after``). The server runs serve's default head backend
  (``--head-backend auto``: ``onednn`` for this ACT policy on a CPU, ``aten`` on a GPU); what the loaded
  policy ran is ``viewer_head_backend`` / ``viewer_fusion_backend`` (from ``/api/health``, the option
  as given in ``viewer_head_backend_requested``); with ``--viewer-bf16`` the same walk on a second
  server started with ``--head-precision bfloat16`` (the head's opt-in; attention float32):
  ``viewer_frame_change_ms_p50_bf16`` / ``_p95_bf16``, ``meets_150ms_p95_bf16`` and its loads; with
  ``--viewer-onednn`` the cached walk on two fresh servers up at once, one plain (started with an
  explicit ``--head-backend aten``) and one started with
  ``--head-backend onednn`` (fusion and ACT head linear layers on oneDNN, float32), each frame shown
  on both in turn (the order alternating): ``viewer_frame_change_ms_p50_onednn`` / ``_p95_onednn``,
  ``meets_150ms_p95_onednn``, the plain server's figures of the same walk
  (``viewer_frame_change_ms_p50_aten_paired`` / ``_p95_aten_paired``), the median per-frame ratio
  ``viewer_onednn_speedup_paired`` (plain / onednn), ``frame_change_ms_onednn`` and its loads;
- ``train_steps_per_s_cached`` / ``_uncached``: ``stereopatch.training.train.train`` at the paper preset with
  the frozen features from the cache / computed on the fly (same seed and batches;
  ``train_batch_size`` samples per step; the cache's one-off fill is outside both);
- ``ddp2_vs_single_max_loss_diff``: max |loss difference| over the logged steps between two gloo
  processes (``stereopatch.core.distributed.launch_local``, as ``torchrun`` would start them) and one
  process at the same global batch, dropout off (dropout masks are each process's own);
- ``stage_ms``: warm batch-1 p50/p95 of the RGB encoder, depth encoder, fusion, wrist and head
  (``workbench.diagnostics.engine.profile_policy``) on ``--device``, their serial sums and the
  headroom against 33.3 ms (30 Hz); with DP at 4 DDIM steps too unless ``--quick``.

The viewer's server runs its policies on ``--device`` too (``workbench serve --device``). ``--quick`` (fewer frames,
steps and repetitions) finishes within a few minutes on a 2-core CPU. ``--smoke`` checks the
plumbing in seconds (``scripts/gpu_check.sh --smoke``): tiny random encoders of the real structure
(patch 16 / 14, the real loaders) on the paper's 20x40 grid with a tiny ACT head, a few frames and
steps; its figures are not the paper preset's. ``--no-viewer`` / ``--no-ddp`` / ``--no-train`` leave those parts out. Load averages at start and end
are in the output: other work on the machine inflates every figure.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import sys
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "app"))

SOURCE_EPISODES = ROOT / "sample_data" / "episodes" / "stack_extract"


def pct(xs: list[float], q: float) -> float | None:
    return round(float(np.percentile(np.asarray(xs), q)), 1) if xs else None


def short_episodes(dst: Path, frames: int | list[int], n: int = 2) -> list[Path]:
    """The first ``frames`` frames (one count, or one per episode) of ``n`` bundled stack_extract
    episodes, written as episodes of their own."""
    from stereopatch.data.store import EpisodeWriter, list_episodes, open_episode

    counts = [frames] * n if isinstance(frames, int) else list(frames)
    out = []
    for i, src in enumerate(list_episodes(SOURCE_EPISODES)[:len(counts)]):
        ep = open_episode(src)
        p = dst / f"ep{i}"
        with EpisodeWriter(p, ep.meta, fsync=False) as w:
            for t in range(min(counts[i], len(ep))):
                w.append(ep.frame(t))
            w.close(ep.manifest.get("outcome"))
        out.append(p)
    return out


VIEWER_OPTIONS = {"bf16": ["--head-precision", "bfloat16"]}


async def paired_walk(urls: list[str], frames: list[int], episode: str, first_timeout: float = 300.0,
                      timeout: float = 120.0) -> list[list[float]]:
    """Frame changes as a browser sees them (``wsclient.frame_change_ms``'s timing) on several servers
    up at once: one headless client each, every frame shown on each server in turn, the order
    alternating from frame to frame, so that the machine's load hits all of them alike."""
    import contextlib

    from workbench.viewer.wsclient import HeadlessViewer, _ready

    out: list[list[float]] = [[] for _ in urls]
    async with contextlib.AsyncExitStack() as stack:
        vs = [await stack.enter_async_context(HeadlessViewer(u)) for u in urls]
        for v in vs:
            await v.wait(lambda v: any("ready t=" in c for c in v.markdown.values()), first_timeout)
            await v.set("Episode", episode)
            await v.wait(lambda v: _ready(v, 0, episode), first_timeout)  # a new episode opens at frame 0
        for i, t in enumerate(frames):
            for j in (range(len(vs)) if i % 2 == 0 else reversed(range(len(vs)))):
                t0 = time.monotonic()
                await vs[j].set("Frame", int(t))
                t1 = await vs[j].wait(lambda v, t=t: _ready(v, t, episode), timeout)
                out[j].append((t1 - t0) * 1e3)
    return out


def onednn_paired(args: list[str], env: dict, frames: list[int], episode: str) -> dict:
    """The cached walk on two fresh servers up at once, ``--head-backend aten`` and ``onednn``, frames
    interleaved (:func:`paired_walk`): the ``_onednn`` keys, the same walk's ``aten`` figures
    (``_aten_paired``) and the median per-frame ratio (``viewer_onednn_speedup_paired``)."""
    from servers import Served

    with (Served([*args, "--head-backend", "aten"], env=env, timeout=180) as a,
          Served([*args, "--head-backend", "onednn"], env=env, timeout=180) as b):
        lb = round(os.getloadavg()[0], 2)
        ms_a, ms_b = asyncio.run(paired_walk([f"ws://127.0.0.1:{s.info['viewer_port']}" for s in (a, b)], frames,
                                             episode))
    return {"viewer_frame_change_ms_p50_onednn": pct(ms_b, 50), "viewer_frame_change_ms_p95_onednn": pct(ms_b, 95),
            "meets_150ms_p95_onednn": bool(ms_b) and pct(ms_b, 95) < 150.0,
            "viewer_frame_change_ms_p50_aten_paired": pct(ms_a, 50),
            "viewer_frame_change_ms_p95_aten_paired": pct(ms_a, 95),
            "viewer_onednn_speedup_paired": round(statistics.median(x / y for x, y in zip(ms_a, ms_b)), 3)
            if ms_b else None,
            "viewer_frame_change_load_before_onednn": lb,
            "viewer_frame_change_load_after_onednn": round(os.getloadavg()[0], 2),
            "frame_change_ms_onednn": [round(x, 1) for x in ms_b],
            "frame_change_ms_aten_paired": [round(x, 1) for x in ms_a]}


def viewer_figures(ckpt: Path, eps_root: Path, cache: Path, threads: int, n_frames: int, precompute,
                   device: str = "cpu", n_cached: int | None = None, bf16: bool = False, onednn: bool = False) -> dict:
    """Frame changes without and with the feature cache (see the module docstring); with ``bf16`` the
    cached walk again on a fresh server with ``--head-precision bfloat16`` (keys ``_bf16``), with
    ``onednn`` on two fresh servers, aten and ``--head-backend onednn``, interleaved (:func:`onednn_paired`)."""
    import httpx
    from servers import Served

    from workbench.viewer.wsclient import frame_change_ms

    env = {"STEREOPATCH_FEATURE_CACHE": str(cache), "OMP_NUM_THREADS": str(threads)}
    args = ["--policy", str(ckpt), "--episodes", str(eps_root), "--threads", str(threads), "--no-warm", "--device", device]
    with Served(args, env=env, timeout=180) as s:
        url = f"ws://127.0.0.1:{s.info['viewer_port']}"
        eids = sorted(e["id"] for e in httpx.get(s.api + "/api/episodes", timeout=30).json()["episodes"])
        frames = list(range(1, n_frames))
        t0 = time.monotonic()
        uncached = asyncio.run(frame_change_ms(url, frames, episode=eids[0], first_timeout=300))
        viewer_uncached_s = time.monotonic() - t0
        t0 = time.monotonic()
        precompute()
        pass_s = time.monotonic() - t0
        load_before = round(os.getloadavg()[0], 2)
        cached = asyncio.run(frame_change_ms(url, list(range(1, n_cached or n_frames)), episode=eids[1],
                                             first_timeout=300))
        load_after = round(os.getloadavg()[0], 2)
        ran = httpx.get(s.api + "/api/health", timeout=30).json().get("head_backend") or {}
    low: dict = {}
    if onednn:
        low.update(onednn_paired(args, env, list(range(1, n_cached or n_frames)), eids[1]))
    for key, flags in VIEWER_OPTIONS.items():
        if not {"bf16": bf16}[key]:
            continue
        with Served([*args, *flags], env=env, timeout=180) as s:  # fresh: its analysis cache holds none of these frames
            url = f"ws://127.0.0.1:{s.info['viewer_port']}"
            lb = round(os.getloadavg()[0], 2)
            ms = asyncio.run(frame_change_ms(url, list(range(1, n_cached or n_frames)), episode=eids[1],
                                             first_timeout=300))
        low.update({f"viewer_frame_change_ms_p50_{key}": pct(ms, 50), f"viewer_frame_change_ms_p95_{key}": pct(ms, 95),
                    f"meets_150ms_p95_{key}": bool(ms) and pct(ms, 95) < 150.0,
                    f"viewer_frame_change_load_before_{key}": lb,
                    f"viewer_frame_change_load_after_{key}": round(os.getloadavg()[0], 2),
                    f"frame_change_ms_{key}": [round(x, 1) for x in ms]})
    p50u, p50c, p95c = pct(uncached, 50), pct(cached, 50), pct(cached, 95)
    return {"uncached_frame_change_ms_p50": p50u, "uncached_frame_change_ms_p95": pct(uncached, 95),
            "cached_frame_change_ms_p50": p50c, "cached_frame_change_ms_p95": p95c,
            "viewer_frame_change_ms_p50": p50c, "viewer_frame_change_ms_p95": p95c,
            "viewer_frame_change_load_before": load_before, "viewer_frame_change_load_after": load_after,
            "viewer_frame_changes": len(cached), "meets_150ms_p95": p95c is not None and p95c < 150.0,
            "viewer_head_backend_requested": ran.get("requested"),
            "viewer_head_backend": (ran.get("policies") or {}).get(ckpt.name, {}).get("head"),
            "viewer_fusion_backend": (ran.get("policies") or {}).get(ckpt.name, {}).get("fusion"),
            "cache_speedup": round(p50u / p50c, 2) if p50c else None, "frame_changes": len(frames),
            "features_pass_s": round(pass_s, 2), "viewer_uncached_walk_s": round(viewer_uncached_s, 1),
            "frame_change_ms": {"uncached": [round(x, 1) for x in uncached], "cached": [round(x, 1) for x in cached]},
            **low}


def train_figures(cfg, data: list[str], tmp: Path, cache: Path, steps: int, steps_uncached: int, batch: int,
                  device: str, fill) -> dict:
    from stereopatch.training.train import TrainConfig, train

    tc = TrainConfig(steps=steps, batch_size=batch, log_every=steps, val_every=10**9, ckpt_every=10**9,
                     val_fraction=0.0, warmup=2)
    t0 = time.perf_counter()  # fill the cache for every training episode: outside the timed runs
    fill()
    fill_s = time.perf_counter() - t0
    r_c = train(cfg, data, str(tmp / "cached"), tc, cache_dir=str(cache), progress=False, device=device)
    tu = dataclasses.replace(tc, steps=steps_uncached, log_every=steps_uncached, use_cache=False)
    r_u = train(cfg, data, str(tmp / "uncached"), tu, progress=False, device=device)
    return {"train_steps_per_s_cached": round(r_c["log"][-1]["steps_per_s"], 3),
            "train_steps_per_s_uncached": round(r_u["log"][-1]["steps_per_s"], 3),
            "train_speedup": round(r_c["log"][-1]["steps_per_s"] / r_u["log"][-1]["steps_per_s"], 2),
            "train_steps": {"cached": steps, "uncached": steps_uncached}, "train_batch_size": batch, "train_cache_fill_s": round(fill_s, 1)}


def ddp_figures(cfg, data: str, tmp: Path, cache: Path, steps: int, batch: int) -> dict:
    """Two gloo processes against one at the same global batch (CPU, dropout off)."""
    from stereopatch.core.config import to_dict
    from stereopatch.core.distributed import launch_local

    cfg0 = dataclasses.replace(cfg, act=dataclasses.replace(cfg.act, dropout=0.0))
    cj = tmp / "ddp_config.json"
    cj.write_text(json.dumps(to_dict(cfg0)))
    argv = ["train", "--data", data, "--config", str(cj), "--steps", str(steps), "--batch-size", str(batch),
            "--val-fraction", "0", "--log-every", "1", "--cache-dir", str(cache), "--quiet", "--device", "cpu",
            "--threads", "1"]
    curves, secs = {}, {}
    for n in (1, 2):
        t0 = time.perf_counter()
        launch_local(n, [*argv, "--out", str(tmp / f"ddp{n}")], timeout_s=900)
        secs[n] = round(time.perf_counter() - t0, 1)
        log = (tmp / f"ddp{n}" / "train_log.jsonl").read_text().splitlines()
        curves[n] = np.array([json.loads(x)["loss"] for x in log])
    if curves[1].shape != curves[2].shape:
        raise RuntimeError(f"loss curves of different lengths: {curves[1].shape} vs {curves[2].shape}")
    return {"ddp2_vs_single_max_loss_diff": float(np.abs(curves[2] - curves[1]).max()),
            "ddp_steps": steps, "ddp_global_batch": batch, "ddp_final_loss": round(float(curves[1][-1]), 5),
            "ddp_wall_s": {"1": secs[1], "2": secs[2]}}


def stage_figures(ckpt: Path, obs, device: str, reps: int, dp: bool) -> dict:
    import torch

    from stereopatch.checkpoint.store import load_policy
    from stereopatch.core.device import describe, resolve_device
    from workbench.diagnostics.engine import profile_policy

    dev = resolve_device(device)
    pol = load_policy(ckpt, device=dev)
    out: dict = {"device": describe(dev)}
    budgets = profile_policy(pol, obs, reps=reps, warmup=1, control_hz=30.0, stereo=False, end_to_end=False)
    if dp:
        from stereopatch.core.config import with_head
        from stereopatch.model.policy import build_policy

        pd = build_policy(with_head(pol.cfg, "dp"), seed=0).to(dev).eval()
        budgets += profile_policy(pd, obs, reps=reps, warmup=1, control_hz=30.0, stereo=False, dp_steps=[4],
                                  end_to_end=False)
    for i, b in enumerate(budgets):
        key = "act" if i == 0 else "dp4"
        d = b.to_dict()
        out[key] = {"stage_ms": {s["name"]: {"p50": round(s["p50_ms"], 2), "p95": round(s["p95_ms"], 2)}
                                 for s in d["stages"]},
                    "serial_p50_ms": round(d["serial_p50_ms"], 1), "serial_p95_ms": round(d["serial_p95_ms"], 1),
                    "budget_ms": round(d["budget_ms"], 2), "headroom_ms": round(d["headroom_ms"], 1),
                    "fits_30hz": d["fits"], "label": b.label}
    del pol
    if dev.type == "cuda":
        torch.cuda.empty_cache()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames, steps and repetitions (minutes on a CPU)")
    ap.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps: training, features, stages")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads here and in the viewer's server")
    ap.add_argument("--dinov3", default=None, help="a local DINOv3 model directory (default: random weights)")
    ap.add_argument("--defm", default=None, help="a local DeFM .pth file (default: random weights)")
    ap.add_argument("--no-viewer", action="store_true", help="leave out the viewer's frame changes")
    ap.add_argument("--no-ddp", action="store_true", help="leave out the data-parallel comparison")
    ap.add_argument("--viewer-bf16", action="store_true",
                    help="walk the cached frames again with workbench serve --head-precision bfloat16 (the opt-in)")
    ap.add_argument("--viewer-onednn", action="store_true",
                    help="walk the cached frames again on two servers, --head-backend aten and onednn, interleaved")
    ap.add_argument("--no-train", action="store_true", help="leave out the training steps/s")
    ap.add_argument("--smoke", action="store_true", help="tiny encoders and head, a few frames: plumbing only")
    a = ap.parse_args()
    import torch

    from stereopatch.checkpoint.store import load_policy, save_policy
    from stereopatch.core.config import get_preset
    from stereopatch.data.store import open_episode
    from stereopatch.core.device import DeviceError, resolve_device
    from stereopatch.encoders.testing import paper_perception_with
    from stereopatch.training.features import precompute
    from stereopatch.model.policy import build_policy

    try:
        dev = resolve_device(a.device)
    except DeviceError as e:
        print(f"bench/paper_preset.py: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    q = a.quick
    n_frames, steps, steps_u, batch, ddp_steps, reps = (7, 3, 2, 4, 2, 3) if q else (16, 6, 3, 8, 4, 20)
    n_cached = 13 if q else 21  # the cached episode's frames: 12 (20) frame changes for the viewer's p95
    if a.smoke:
        n_frames, steps, steps_u, batch, ddp_steps, reps = 3, 2, 1, 2, 1, 2
        n_cached = 3
    t_start = time.monotonic()
    out: dict = {"bench": "paper_preset", "quick": q, "smoke": a.smoke, "threads": a.threads, "cpus": os.cpu_count(),
                 "torch": torch.__version__, "load_avg_1m_at_start": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="paper-preset-") as tmp_s:
        tmp = Path(tmp_s)
        cfg = dataclasses.replace(get_preset("paper"), head="act")
        if a.smoke:
            from stereopatch.core.config import ACTConfig
            from stereopatch.encoders.testing import tiny_paper_perception

            per, random_w = tiny_paper_perception(tmp / "weights"), True
            cfg = dataclasses.replace(cfg, act=ACTConfig(d_model=32, nheads=2, enc_layers=1, dec_layers=1, cvae_layers=1,
                                                         ffn_dim=64, latent_dim=8, token_pool=1))
        else:
            per, random_w = paper_perception_with(tmp / "weights", a.dinov3, a.defm)
        cfg = dataclasses.replace(cfg, perception=per)
        pol = build_policy(cfg, seed=0).eval()
        enc = ("tiny random DINOv3 / DeFM of the real structure, tiny ACT (smoke)" if a.smoke else
               "random-weight DINOv3 ViT-S/16 + DeFM ViT-S/14 (real architectures)" if random_w else
               {"dinov3": per.rgb.path, "defm": per.depth.path})
        out.update(head_tokens=int(pol.head_tokens), grid=list(per.grid), image_hw=list(per.image_size), encoders=enc)
        ckpt = save_policy(pol, tmp / "policy", training_state=False)
        del pol
        eps = short_episodes(tmp / "episodes", [n_frames, n_cached])
        cache = tmp / "features"
        obs = open_episode(eps[0]).observation(0)
        t0 = time.monotonic()
        out["stages"] = stage_figures(ckpt, obs, str(dev), reps, dp=not (q or a.smoke))
        secs = {"stages": round(time.monotonic() - t0, 1)}

        def one_pass() -> None:
            p = load_policy(ckpt, device=dev)
            out["features_pass"] = precompute(p, [eps[1]], str(cache), progress=False)

        t0 = time.monotonic()
        if a.no_viewer:
            one_pass()
            out["features_pass_s"] = round(time.monotonic() - t0, 2)
        else:
            out.update(viewer_figures(ckpt, tmp / "episodes", cache, a.threads, n_frames, one_pass, str(dev), n_cached,
                                      bf16=a.viewer_bf16, onednn=a.viewer_onednn))
            out["meets_300ms_p95"] = bool(out["cached_frame_change_ms_p95"] is not None
                                          and out["cached_frame_change_ms_p95"] < 300.0)
        secs["viewer"] = round(time.monotonic() - t0, 1)
        t0 = time.monotonic()
        def fill() -> None:  # the other episode too (the viewer's pass stored the second one)
            precompute(load_policy(ckpt, device=dev), eps, str(cache), progress=False)

        if not a.no_train:
            out.update(train_figures(cfg, [str(tmp / "episodes")], tmp, cache, steps, steps_u, batch, str(dev), fill))
            secs["train"] = round(time.monotonic() - t0, 1)
        if not a.no_ddp:
            t0 = time.monotonic()
            out.update(ddp_figures(cfg, str(tmp / "episodes"), tmp, cache, ddp_steps, 4))
            secs["ddp"] = round(time.monotonic() - t0, 1)
    out["seconds"] = {**secs, "total": round(time.monotonic() - t_start, 1)}
    out["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
