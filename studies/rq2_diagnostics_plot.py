"""One figure from the JSON files ``studies/rq2_diagnostics.py`` writes (any number of splits, frames
and cells):

    python studies/rq2_diagnostics_plot.py sample_data/studies/rq2/analysis/diagnostics_9x10_*.json \\
        --out sample_data/studies/rq2/analysis/diagnostics_9x10.png

Panels, one group of bars per cell and a light (seen) / dark (held-out) pair per group:

1. input swaps: the median action change when the next episode's depth (``d_depth``) or RGB
   (``d_rgb``) replaces the frame's own, log scale;
2. the share of the action-response saliency on the wrist camera's tokens;
3. StereoPatch only: the cross-attention mass of the object's RGB patch on its own depth cell and on
   its 3x3 neighbourhood, against what a uniform attention over the grid puts there.

Only one frame is drawn (``--frame``, default: the smallest in the files).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SPLITS = ("seen", "heldout")


def load(paths: list[str]) -> list[dict]:
    runs = []
    for p in paths:
        try:
            d = json.loads(Path(p).read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"{p}: not a readable JSON file ({e})") from None
        if not isinstance(d, dict) or d.get("split") not in SPLITS or not isinstance(d.get("cells"), dict):
            raise SystemExit(f"{p}: not an rq2_diagnostics.py output (needs 'split' seen|heldout and 'cells')")
        d.setdefault("frame", 0)
        runs.append(d)
    return runs


def short(name: str) -> str:
    return name.split("-act-")[0].replace("_", " ")


def uniform_masses(grid: tuple[int, int], cell: tuple[int, int]) -> tuple[float, float]:
    """What a uniform attention over the grid puts on ``cell`` and on its 3x3 neighbourhood."""
    H, W = grid
    r, c = cell
    n = sum(1 for dr in (-1, 0, 1) for dc in (-1, 0, 1) if 0 <= r + dr < H and 0 <= c + dc < W)
    return 1.0 / (H * W), n / (H * W)


def plot(runs: list[dict], out: str, frame: int | None = None, grid: tuple[int, int] = (10, 20)) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    if frame is None:
        frame = min(r["frame"] for r in runs)
    runs = [r for r in runs if r["frame"] == frame]
    if not runs:
        raise SystemExit(f"no file is for frame {frame}")
    by = {(r["split"], name): c for r in runs for name, c in r["cells"].items()}
    names = list(dict.fromkeys(name for r in runs for name in r["cells"]))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), gridspec_kw={"width_ratios": [2.2, 1.4, 1.0]})
    colours = {"seen": "#9ecae1", "heldout": "#08519c"}
    x = np.arange(len(names))
    # 1. swaps
    ax = axes[0]
    w = 0.2
    for j, (key, hatch) in enumerate((("d_depth_median", ""), ("d_rgb_median", "//"))):
        for i, sp in enumerate(SPLITS):
            vals = [((by.get((sp, n)) or {}).get("swap") or {}).get(key) for n in names]
            pos = x + (2 * j + i - 1.5) * w
            ax.bar(pos, [v if v else np.nan for v in vals], w, color=colours[sp], hatch=hatch, edgecolor="k",
                   linewidth=0.5, label=f"{'depth' if j == 0 else 'RGB'} swapped, {sp}")
            for p, v in zip(pos, vals):
                if v == 0:
                    ax.annotate("0", (p, 0), xytext=(0, 2), textcoords="offset points", ha="center", fontsize=7,
                                xycoords=("data", "axes fraction"))
    ax.set_yscale("log")
    ax.set_xticks(x, [short(n) for n in names])
    ax.set_ylabel("median action change (RMS, normalised units)")
    ax.set_title("what moves the actions: another episode's depth or RGB")
    ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ax.grid(axis="y", alpha=0.3)
    # 2. wrist share of the saliency
    ax = axes[1]
    for i, sp in enumerate(SPLITS):
        vals = []
        for n in names:
            eps = (by.get((sp, n)) or {}).get("episodes") or []
            fr = [e["wrist_saliency_fraction"] for e in eps if "wrist_saliency_fraction" in e]
            vals.append(float(np.mean(fr)) if fr else np.nan)
        ax.bar(x + (i - 0.5) * 0.38, vals, 0.38, color=colours[sp], edgecolor="k", linewidth=0.5, label=sp)
    ax.set_xticks(x, [short(n) for n in names], rotation=20)
    ax.set_ylim(0, 1)
    ax.set_ylabel("share of saliency on the wrist camera")
    ax.set_title("which camera the actions hinge on")
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    # 3. StereoPatch attention vs uniform
    ax = axes[2]
    sp_names = [n for n in names if any("attention_self_mass" in (e or {}) for sp in SPLITS
                                        for e in ((by.get((sp, n)) or {}).get("episodes") or []))]
    labels, measured, uniform = [], [], []
    for n in sp_names:
        for sp in SPLITS:
            eps = [e for e in ((by.get((sp, n)) or {}).get("episodes") or []) if "attention_self_mass" in e]
            if not eps:
                continue
            u = [uniform_masses(grid, tuple(e["attention_patch"])) if "attention_patch" in e else
                 (1 / (grid[0] * grid[1]), 9 / (grid[0] * grid[1])) for e in eps]
            for what, key, k in (("own cell", "attention_self_mass", 0), ("3x3", "attention_neighbourhood_mass", 1)):
                labels.append(f"{sp}\n{what}" if len(sp_names) == 1 else f"{short(n)}\n{sp}\n{what}")
                measured.append(float(np.mean([e[key] for e in eps])))
                uniform.append(float(np.mean([t[k] for t in u])))
    if labels:
        xx = np.arange(len(labels))
        ax.bar(xx, measured, 0.6, color=["#9ecae1" if "seen" in lab else "#08519c" for lab in labels],
               edgecolor="k", linewidth=0.5, label="measured")
        ax.scatter(xx, uniform, marker="_", s=600, linewidths=2, color="#d62728", zorder=3, label="uniform attention")
        ax.set_xticks(xx, labels, fontsize=7)
        ax.set_yscale("log")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    ax.set_ylabel("attention mass (mean over blocks and heads)")
    ax.set_title(("StereoPatch: " if len(sp_names) == 1 else "") + "the object patch's cross-attention")
    ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"workbench diagnostics on the evaluation episodes (frame {frame})")
    fig.tight_layout()
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="JSON files written by rq2_diagnostics.py --json")
    ap.add_argument("--out", required=True, help="the figure (.png or .svg)")
    ap.add_argument("--frame", type=int, default=None, help="which frame's files to draw (default: the smallest)")
    a = ap.parse_args(argv)
    print(plot(load(a.files), a.out, a.frame))
    return 0


if __name__ == "__main__":
    sys.exit(main())
