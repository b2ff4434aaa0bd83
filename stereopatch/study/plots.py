"""Study plots (matplotlib, imported only here and by the probe-study plot; optional extra ``studies``).

One figure, two panels:

1. success vs coverage per variant: held-out (solid) and seen (dashed) success rates against
   demonstrations per anchor (or demonstrations), with 95% Wilson interval bars;
2. seen vs held-out per variant: grouped bars at each coverage level, with interval bars.

Tasks without a seen/held-out split plot their single success rate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def _x(g: dict[str, Any]) -> float:
    c = g["coverage"]
    return float(c["demos_per_anchor"] if c.get("n_anchors") else c["demos"])


def _err(s: dict[str, Any]) -> tuple[float, float]:
    # seeds pooled: the interval that includes seed-to-seed variation (report.seed_interval)
    lo, hi = s["ci95_seeds"] if len(s.get("seed_rates") or ()) > 1 else s["ci95"]
    return max(0.0, s["rate"] - lo), max(0.0, hi - s["rate"])


def save_plots(rep: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in (".png", ".svg"):
        raise ValueError(f"plot: {path} must end in .png or .svg")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise SystemExit("plots need matplotlib: pip install 'stereopatch-workbench[studies]'") from None

    groups = rep["groups"]
    split = bool(groups) and "seen" in groups[0]["splits"]
    variants = list(dict.fromkeys(g["variant"] + ("" if g["head"] == "act" else f"-{g['head']}") for g in groups))
    colors = {v: plt.get_cmap("tab10")(i % 10) for i, v in enumerate(variants)}
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5.6))

    def name(g):
        return g["variant"] + ("" if g["head"] == "act" else f"-{g['head']}")

    anchored = bool(groups) and bool(groups[0]["coverage"].get("n_anchors"))
    ticks = sorted({_x(g) for g in groups})
    step = min([b - a for a, b in zip(ticks, ticks[1:])] or [1.0])
    for vi, v in enumerate(variants):
        gs = sorted((g for g in groups if name(g) == v), key=_x)
        if not gs:
            continue
        for si, (sname, style, marker) in enumerate((("heldout", "-", "o"), ("seen", "--", "s")) if split
                                                    else (("all", "-", "o"),)):
            # a small horizontal offset per variant and split keeps the interval bars apart
            off = step * 0.06 * (vi - (len(variants) - 1) / 2 + 0.35 * si)
            xs = [_x(g) + off for g in gs]
            ss = [g["splits"][sname] for g in gs]
            err = list(zip(*[_err(s) for s in ss]))
            ax1.errorbar(xs, [s["rate"] for s in ss], yerr=err, color=colors[v], linestyle=style, marker=marker,
                         capsize=3, label=f"{v} ({'held-out' if sname == 'heldout' else sname})" if split else v)
    ax1.set_xticks(ticks)
    ax1.set_xticklabels([f"{t:g}" for t in ticks])
    ax1.set_xlim(ticks[0] - step * 0.5, ticks[-1] + step * 0.5) if ticks else None
    ax1.set_xlabel("demonstrations per anchor" if anchored else "demonstrations")
    several = any(g.get("seeds", 1) > 1 for g in groups)
    ax1.set_ylabel("success rate (95% Wilson interval" + (", seeds pooled with their spread)" if several else ")"))
    ax1.set_ylim(-0.02, 1.02)
    ax1.set_title("success vs coverage" + (" (solid: held-out, dashed: seen)" if split else ""))
    ax1.grid(alpha=0.3)
    # legends below the axes, never over the points and bars
    ax1.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.13))

    labels = sorted({g["coverage"]["label"] for g in groups}, key=lambda lb: next(_x(g) for g in groups
                                                                                  if g["coverage"]["label"] == lb))
    keys = ("seen", "heldout") if split else ("all",)
    width = 0.8 / max(1, len(variants) * len(keys))
    for ci, lb in enumerate(labels):
        for vi, v in enumerate(variants):
            g = next((g for g in groups if name(g) == v and g["coverage"]["label"] == lb), None)
            if g is None:
                continue
            for si, sk in enumerate(keys):
                s = g["splits"][sk]
                x = ci + (vi * len(keys) + si) * width - 0.4 + width / 2
                lo, hi = _err(s)
                ax2.bar(x, s["rate"], width * 0.95, color=colors[v], alpha=1.0 if sk != "seen" else 0.45,
                        yerr=[[lo], [hi]], capsize=2, edgecolor="black", linewidth=0.3,
                        label=(f"{v}" if ci == 0 and si == len(keys) - 1 else None))
    ax2.set_xticks(range(len(labels)))
    ax2.set_xticklabels([f"coverage {lb}" for lb in labels])
    ax2.set_ylim(0, 1.02)
    ax2.set_ylabel("success rate")
    ax2.set_title("seen (light) vs held-out (dark) per variant" if split else "success per variant")
    ax2.grid(alpha=0.3, axis="y")
    ax2.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.13))
    fig.suptitle(f"{rep['name']} ({rep['task']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
