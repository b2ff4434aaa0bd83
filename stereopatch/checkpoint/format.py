"""What a checkpoint's ``config.json`` holds, and its validation (``check_meta``).

``config.json`` is one JSON object written by ``checkpoint.save_policy``::

    format               "stereopatch-policy"
    schema_version       1
    stereopatch_version  the version that saved it (string)
    created_utc          ISO time (string)
    policy               the PolicyConfig (config.to_dict); unknown keys are an error
    encoders             {"rgb": REC, "depth": REC}: one record per encoder the perception variant
                         uses. REC: kind (must be the config's), class, out_dim, patch, n_prefix,
                         weights ("model.safetensors" for compact stand-ins, "external" for real
                         encoders, which also record path and files {path: {sha256, bytes}})
    weights              {file: "model.safetensors", sha256 (64 hex digits), bytes, tensors,
                          ema: "none" | "separate" | "merged", training_state}
    parameters           {trainable, frozen, ema}: parameter counts
    ema_step             DP's EMA step count
    head                 {kind, chunk, horizon, action_offset}

``check_meta`` checks the type (and range, and name) of every one of these that is present and that
the required ones (format, schema_version, policy, encoders, weights) are; keys it does not know
are ignored. Every problem is a ``CheckpointError`` naming the file and the field path.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

from stereopatch import __version__
from stereopatch.core.config import ConfigError, PolicyConfig, from_dict
from stereopatch.core.validation import DataError, check_bool, check_choice, check_int, check_mapping, check_str, known

FORMAT = "stereopatch-policy"
SCHEMA_VERSION = 1
WEIGHTS, CONFIG, STATS = "model.safetensors", "config.json", "stats.json"
REAL_ENCODERS = ("dinov3", "defm", "dinov2s", "dinov2s_depth")
ENCODER_KINDS = ("compact_rgb", "compact_depth") + REAL_ENCODERS
EMA_MODES = ("none", "separate", "merged")
BRANCHES = ("rgb", "depth")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


class CheckpointError(DataError):
    """A checkpoint is missing, incomplete, corrupted or does not match its own description."""


def check_meta(meta: Any, file: Path, branches: tuple[str, ...] | None = None) -> PolicyConfig:
    """Validate the parsed ``config.json`` of ``file``; returns its PolicyConfig. ``branches``: the
    encoder branches the policy uses (default: from the config's perception variant)."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{file} is not a StereoPatch policy config (format "
                              f"{meta.get('format') if isinstance(meta, dict) else None!r}, expected {FORMAT!r})")
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise CheckpointError(f"{file} has schema version {version!r}; this StereoPatch ({__version__}) reads "
                              f"schema version {SCHEMA_VERSION} only. The checkpoint was written by a different "
                              f"version: load it with that version, or re-save it from there.")
    if "policy" not in meta:
        raise CheckpointError("missing: the policy config", file=file, field="policy")
    try:
        cfg = from_dict(PolicyConfig, meta["policy"])
    except ConfigError as e:
        raise CheckpointError(e.problem, file=file, field=_path("policy", e.field)) from None
    try:
        for k in ("stereopatch_version", "created_utc"):
            if k in meta:
                check_str(meta[k], k)
        _check_weights(meta, cfg)
        _check_encoders(meta, cfg, branches)
        if "parameters" in meta:
            for k, v in check_mapping(meta["parameters"], "parameters").items():
                check_int(v, f"parameters.{k}", min=0)
        if "ema_step" in meta:
            check_int(meta["ema_step"], "ema_step", min=0)
        if "head" in meta:
            _check_head(meta["head"], cfg)
    except CheckpointError:
        raise
    except DataError as e:
        raise CheckpointError(e.problem, file=file, field=e.field) from None
    return cfg


def _path(prefix: str, field: str | None) -> str:
    return prefix if not field else f"{prefix}.{field}"


def _need(d: Mapping[str, Any], where: str, keys: tuple[str, ...]) -> None:
    missing = [k for k in keys if k not in d]
    if missing:
        raise DataError(f"missing {', '.join(repr(k) for k in missing)}", field=where)


def _check_weights(meta: dict[str, Any], cfg: PolicyConfig) -> None:
    if "weights" not in meta:
        raise DataError(f"missing: the record of {WEIGHTS} (file, sha256, ema)", field="weights")
    w = check_mapping(meta["weights"], "weights")
    _need(w, "weights", ("file", "sha256", "ema"))
    if w["file"] != WEIGHTS:
        raise DataError(f"must be {WEIGHTS!r}, got {w['file']!r}", field="weights.file")
    if not isinstance(w["sha256"], str) or not _SHA256.match(w["sha256"]):
        raise DataError(f"expected 64 lowercase hex digits, got {w['sha256']!r}", field="weights.sha256")
    check_choice(w["ema"], "weights.ema", EMA_MODES)
    has_ema = cfg.head == "dp" and cfg.dp.use_ema
    if w["ema"] != "none" and not has_ema:
        raise DataError(f"{w['ema']!r} EMA weights, but the policy keeps none (only DP with use_ema does)",
                        field="weights.ema")
    for k in ("bytes", "tensors"):
        if k in w:
            check_int(w[k], f"weights.{k}", min=0)
    if "training_state" in w:
        check_bool(w["training_state"], "weights.training_state")


def _check_encoders(meta: dict[str, Any], cfg: PolicyConfig, branches: tuple[str, ...] | None) -> None:
    from stereopatch.model.perception import uses_encoders

    if branches is None:
        use = uses_encoders(cfg.perception.variant)
        branches = tuple(b for b, u in zip(BRANCHES, use) if u)
    if "encoders" not in meta:
        raise DataError("missing: one record per encoder the policy uses", field="encoders")
    recs = check_mapping(meta["encoders"], "encoders")
    for b in recs:
        if b not in branches:
            raise DataError(f"{b!r} is not an encoder branch of this {cfg.perception.variant!r} policy; "
                            f"it uses: {known(branches) or 'none'}", field="encoders")
    for b in branches:
        where = f"encoders.{b}"
        if b not in recs:
            raise DataError(f"missing: the {cfg.perception.variant!r} policy uses a {b} encoder", field=where)
        rec = check_mapping(recs[b], where)
        _need(rec, where, ("kind",))
        kind = check_choice(rec["kind"], f"{where}.kind", ENCODER_KINDS)
        want = getattr(cfg.perception, b).kind
        if kind != want:
            raise DataError(f"{kind!r}, but the policy config's {b} encoder is {want!r}", field=f"{where}.kind")
        for k, lo in (("out_dim", 1), ("patch", 1), ("n_prefix", 0)):
            if k in rec:
                check_int(rec[k], f"{where}.{k}", min=lo)
        for k in ("class", "path", "weights"):
            if k in rec:
                check_str(rec[k], f"{where}.{k}")
        if "seed" in rec:
            check_int(rec["seed"], f"{where}.seed")
        if kind in REAL_ENCODERS and "files" in rec:
            files = check_mapping(rec["files"], f"{where}.files")
            for i, (path, v) in enumerate(files.items()):
                fw = f"{where}.files[{i}]"
                v = check_mapping(v, fw)
                _need(v, fw, ("sha256",))
                if not isinstance(v["sha256"], str) or not _SHA256.match(v["sha256"]):
                    raise DataError(f"sha256 of {path}: expected 64 lowercase hex digits, got {v['sha256']!r}",
                                    field=fw)
                if "bytes" in v:
                    check_int(v["bytes"], f"{fw}.bytes", min=0)


def _check_head(h: Any, cfg: PolicyConfig) -> None:
    h = check_mapping(h, "head")
    if "kind" in h and check_choice(h["kind"], "head.kind", ("act", "dp")) != cfg.head:
        raise DataError(f"{h['kind']!r}, but the policy config's head is {cfg.head!r}", field="head.kind")
    if "chunk" in h:
        check_int(h["chunk"], "head.chunk", min=1)
    if h.get("horizon") is not None:
        check_int(h["horizon"], "head.horizon", min=1)
    if "action_offset" in h:
        check_int(h["action_offset"], "head.action_offset", min=0)
