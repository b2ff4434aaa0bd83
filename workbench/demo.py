"""``workbench demo``: what the workbench can show today, printed to the terminal.

Until the browser app lands, the README's run command starts this: it builds the compact
StereoPatch perception, renders a frame of the built-in simulator (or a synthetic scene when the
simulator is unavailable), runs the capture path and prints, for one RGB patch, where each
cross-attention head looks, plus the per-stage timing.
"""

from __future__ import annotations

import json
import time

import numpy as np


def _frame(task: str, seed: int):
    """(rgb, depth, source) from the simulator, or a synthetic box on a table."""
    try:
        from stereopatch.envs import make_env

        env = make_env(task)
        try:
            obs = env.reset(seed=seed)
            return obs.rgb, obs.depth, f"sim:{task} seed {seed}"
        finally:
            env.close()
    except Exception as e:  # noqa: BLE001 - fall back to a synthetic scene, say why
        rng = np.random.default_rng(seed)
        rgb = rng.integers(0, 256, (160, 320, 3), dtype=np.uint8)
        depth = np.full((160, 320), 1.0, np.float32)
        depth[60:100, 140:180] = 0.9
        rgb[60:100, 140:180] = (200, 40, 40)
        return rgb, depth, f"synthetic ({type(e).__name__}: {e})"


def demo(task: str = "stack_extract", seed: int = 0, row: int = 5, col: int = 10, as_json: bool = False) -> int:
    """Encode and fuse one frame with the compact preset and report one patch's attention.

    Args:
        task: built-in simulator task to render the frame from.
        seed: reset seed of the simulator (or of the synthetic scene).
        row: patch row of the RGB query patch (0 = top).
        col: patch column of the RGB query patch (0 = left).
        as_json: print one JSON object instead of text.
    """
    import torch

    from stereopatch.core.config import compact_perception
    from stereopatch.core.geometry import cell_index
    from stereopatch.model.perception import Perception

    torch.manual_seed(seed)
    perception = Perception(compact_perception("stereopatch"))
    rgb, depth, source = _frame(task, seed)
    timing: dict[str, float] = {}
    t = time.perf_counter()
    with torch.inference_mode():
        tokens, trace = perception(torch.from_numpy(rgb)[None], torch.from_numpy(depth)[None], capture=True,
                                   timing=timing)
    timing["total"] = (time.perf_counter() - t) * 1e3
    grid = trace.grid
    p = cell_index(row, col, grid)
    heads = []
    for block, alpha in enumerate(trace.alpha):
        for h in range(alpha.shape[1]):
            a = alpha[0, h, p].numpy()
            j = int(a.argmax())
            heads.append({"block": block, "head": h, "peak_cell": [j // grid[1], j % grid[1]],
                          "peak_weight": round(float(a.max()), 4)})
    out = {"source": source, "grid": list(grid), "tokens": list(tokens.shape), "query_patch": [row, col],
           "heads": heads, "timing_ms": {k: round(v, 2) for k, v in timing.items()},
           "note": "untrained fusion weights: attention is near uniform until a policy is trained"}
    if as_json:
        print(json.dumps(out))
    else:
        print(f"StereoPatch compact perception on {source}")
        print(f"  grid {grid[0]}x{grid[1]}, tokens {tuple(tokens.shape)}")
        for hd in heads:
            print(f"  block {hd['block']} head {hd['head']}: patch ({row},{col}) attends most to cell "
                  f"{tuple(hd['peak_cell'])} (weight {hd['peak_weight']:.4f})")
        print("  timing ms: " + ", ".join(f"{k} {v:.1f}" for k, v in out["timing_ms"].items()))
        print(f"  {out['note']}")
    return 0
