"""``stereopatch checkpoint info``: a checkpoint's summary on the terminal or as JSON
(:func:`stereopatch.checkpoint.store.describe`). Nothing heavy is imported at module level, so the
command's ``--help`` (built from this signature) answers without loading torch."""

from __future__ import annotations

import json as _json
from typing import Annotated

import tyro


def info(path: "Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar='PATH')]", json: bool = False) -> int:  # noqa: A002 - the CLI flag is --json
    """Print a checkpoint's config summary, parameter counts, encoders and normalisation stats.

    Args:
        path: the checkpoint directory (or a file inside it).
        json: print one JSON object instead of text.
    """
    import sys

    from stereopatch.checkpoint.store import CheckpointError, describe

    try:
        info_d = describe(path)
    except CheckpointError as e:
        if json:
            print(_json.dumps({"path": str(path), "error": str(e)}))
        else:
            print(f"stereopatch checkpoint info: {e}", file=sys.stderr)
        return 1
    if json:
        print(_json.dumps(info_d))
        return 0 if not info_d["problems"] else 1
    pc = info_d["parameters"]
    w = info_d["weights"]
    lines = [
        f"checkpoint   {info_d['path']}",
        f"name         {info_d['name']}  (schema {info_d['schema_version']}, stereopatch "
        f"{info_d['stereopatch_version']}, saved {info_d['created_utc']})",
        f"head         {info_d['head']}  chunk {info_d['chunk']}, horizon {info_d['horizon']}, "
        f"n_obs_steps {info_d['n_obs_steps']}, n_action_steps {info_d['n_action_steps']}, "
        f"temporal_ensemble {info_d['temporal_ensemble']}",
        f"perception   {info_d['perception']['variant']} on a {info_d['perception']['grid'][0]}x"
        f"{info_d['perception']['grid'][1]} grid, images {info_d['perception']['image_size'][1]}x"
        f"{info_d['perception']['image_size'][0]}, fusion width {info_d['perception']['fusion_width']}",
        f"state/action {info_d['state_dim']} / {info_d['action_dim']} dims, normalisation {info_d['normalization']} "
        f"({info_d['normalization_mode']})",
        f"parameters   trainable {pc.get('trainable', 0):,}  frozen {pc.get('frozen', 0):,}  "
        f"ema {pc.get('ema', 0):,}",
        f"weights      {w.get('file')}  {w.get('bytes', 0) / 1e6:.2f} MB, {w.get('stored_tensors')} tensors, "
        f"ema {w.get('ema')}, sha256 {str(w.get('sha256'))[:16]}...",
    ]
    for branch, r in info_d["encoders"].items():
        where = r.get("path", r.get("weights"))
        lines.append(f"encoder      {branch}: {r['kind']} ({r.get('class')}, {r.get('out_dim')} wide, "
                     f"patch {r.get('patch')}) "
                     f"weights {where} [{r['status']}]")
    s = info_d["stats"]
    for k in ("state", "action"):
        lines.append(f"stats        {k}: mean {_fmt(s[k]['mean'])} std {_fmt(s[k]['std'])} "
                     f"min {_fmt(s[k]['min'])} max {_fmt(s[k]['max'])}")
    lines.append(f"stats        from {s['n_samples']} samples")
    for prob in info_d["problems"]:
        lines.append(f"PROBLEM      {prob}")
    print("\n".join(lines))
    return 0 if not info_d["problems"] else 1


def _fmt(xs: list[float]) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in xs) + "]"
