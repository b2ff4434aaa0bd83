"""Task check before training: is ``stack_extract`` height-ambiguous in RGB and not in depth?

Linear probes from the frozen first-frame features (one encoder at a time, all patch tokens
flattened) to the stack height (1-4 blocks): multinomial logistic regression fitted on a training
split, its L2 weight chosen on a validation split, scored on a held-out test split. A second,
*local* probe sees only the 3x3 cells around the stack (projected through the camera), which
separates "the features hold the height" from "a linear read-out can find the stack". RGB should do little better than chance,
depth near-perfectly; otherwise the task leaks height through appearance (perspective size,
visible sides, occlusion) and must be fixed before policies are compared on it.
"""

from __future__ import annotations

import json
import time
from typing import Annotated

import numpy as np
import tyro


def linear_probe(X: np.ndarray, y: np.ndarray, splits: tuple[np.ndarray, np.ndarray, np.ndarray],
                 weight_decays: tuple[float, ...] = (1e-4, 1e-3, 1e-2, 1e-1)) -> dict[str, float]:
    """Multinomial logistic regression on standardised features: fit on ``splits[0]`` (L-BFGS),
    choose the L2 weight on ``splits[1]``, score ``splits[2]``. X (n, d), y (n,) integer labels."""
    import torch

    tr, va, te = splits
    classes, yi = np.unique(y, return_inverse=True)
    mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-6
    Z = torch.tensor((X - mu) / sd, dtype=torch.float32)
    Y = torch.tensor(yi)
    best = None
    for wd in weight_decays:
        W = torch.zeros(Z.shape[1], len(classes), requires_grad=True)
        b = torch.zeros(len(classes), requires_grad=True)
        opt = torch.optim.LBFGS([W, b], max_iter=200, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(Z[tr] @ W + b, Y[tr]) + wd * W.square().sum()
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            acc = [float(((Z[s_] @ W + b).argmax(1) == Y[s_]).float().mean()) for s_ in (va, te)]
        if best is None or acc[0] > best[0]:
            best = (acc[0], acc[1], wd)
    return {"test_accuracy": best[1], "val_accuracy": best[0], "weight_decay": best[2]}


def first_frame_features(task: str, n: int, seed: int, preset: str = "compact", progress: bool = True):
    """Reset ``task`` n times and return (rgb_features (n, d), depth_features (n, d), heights (n,),
    stack-top cells (n, 2), grid) from the preset's frozen encoders."""
    import torch
    from tqdm import tqdm

    from stereopatch.core.config import get_preset
    from stereopatch.envs import make_env
    from stereopatch.model.perception import Perception

    perception = Perception(get_preset(preset).perception)
    env = make_env(task)
    from stereopatch.core.geometry import pixel_to_cell, project

    F_R, F_D, heights, cells = [], [], [], []
    try:
        for i in tqdm(range(n), desc="first frames", disable=not progress):
            obs = env.reset(seed=seed + i)
            st = env.task_state()
            with torch.no_grad():
                f = perception.features(torch.from_numpy(obs.rgb)[None], torch.from_numpy(obs.depth)[None])
            F_R.append(f["rgb"][0].flatten().numpy())
            F_D.append(f["depth"][0].flatten().numpy())
            heights.append(int(st["n_blocks"]))
            uv, _ = project(np.asarray(st["top_pos"])[None], obs.camera)
            r, c = pixel_to_cell(uv[0, 0], uv[0, 1], obs.rgb.shape[:2], perception.grid)
            cells.append((int(r), int(c)))
    finally:
        env.close()
    return np.stack(F_R), np.stack(F_D), np.array(heights), np.array(cells), perception.grid


def local_features(F: np.ndarray, cells: np.ndarray, grid: tuple[int, int], radius: int = 1) -> np.ndarray:
    """Features of the (2 radius + 1)^2 cells around each sample's cell (edge-clamped), flattened."""
    H_p, W_p = grid
    G = F.reshape(len(F), H_p, W_p, -1)
    out = []
    for g, (r, c) in zip(G, cells):
        rows = np.clip(np.arange(r - radius, r + radius + 1), 0, H_p - 1)
        cols = np.clip(np.arange(c - radius, c + radius + 1), 0, W_p - 1)
        out.append(g[rows][:, cols].ravel())
    return np.stack(out)


def task_check(task: str = "stack_extract", episodes: int = 400, seed: int = 50_000, preset: str = "compact",
               json_out: Annotated[str | None, tyro.conf.arg(name="json")] = None, quiet: bool = False) -> int:
    """Linear probes from frozen first-frame RGB / depth features to the stack height.

    Args:
        task: the task to check (stack_extract).
        episodes: number of first frames (reset seeds ``seed .. seed + episodes - 1``).
        seed: first reset seed.
        preset: config preset whose frozen encoders are probed.
        json_out: also write the JSON result to this file.
        quiet: no progress bar.
    """
    t0 = time.perf_counter()
    F_R, F_D, y, cells, grid = first_frame_features(task, episodes, seed, preset, progress=not quiet)
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(y))
    n_tr, n_va = int(0.6 * len(y)), int(0.2 * len(y))
    splits = (idx[:n_tr], idx[n_tr:n_tr + n_va], idx[n_tr + n_va:])
    counts = np.bincount(y[splits[0]])
    out = {
        "task": task, "episodes": int(len(y)), "preset": preset,
        "classes": sorted(int(c) for c in np.unique(y)),
        "chance_accuracy": float(np.mean(y[splits[2]] == np.argmax(counts))),
        "rgb_probe": linear_probe(F_R, y, splits),
        "depth_probe": linear_probe(F_D, y, splits),
        "rgb_probe_local": linear_probe(local_features(F_R, cells, grid), y, splits),
        "depth_probe_local": linear_probe(local_features(F_D, cells, grid), y, splits),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    text = json.dumps(out)
    if json_out:
        with open(json_out, "w") as f:
            f.write(json.dumps(out, indent=2))
    print(text)
    return 0
