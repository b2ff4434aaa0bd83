"""Self-describing policy checkpoints: a directory, never a pickle.

Layout written by ``save_policy(policy, dir)``::

    dir/model.safetensors   trainable weights + compact (seeded stand-in) encoder weights; for DP
                            also the EMA weights under ``ema.<name>`` (or, with
                            ``training_state=False``, only the EMA weights under the plain names)
    dir/config.json         format + schema version, the resolved PolicyConfig (config.to_dict),
                            encoder identity (kind, class, width, patch; for real encoders the
                            weight paths and their sha256), the sha256 of model.safetensors,
                            parameter counts, EMA step
    dir/stats.json          state/action normalisation statistics (normalize.NormStats)

Real encoders' (DINOv3, DeFM) weights are *not* copied: their files are recorded by path and
sha256 and must be present (unchanged) when loading. ``load_policy`` checks everything before it
builds anything and raises ``CheckpointError`` with a message that says what is wrong and what to
do: missing files, unparsable JSON, unknown schema version, truncated or corrupted safetensors, a
weights file whose hash changed, missing/unexpected tensors, shape mismatches against the config,
absent or changed encoder weights. Pickle files (``.pt``, ``.pth``, ``.ckpt``, ...) are refused.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json as _json
import os
from pathlib import Path
from typing import Any

import torch

from stereopatch import __version__
from stereopatch.checkpoint.format import CONFIG, FORMAT, REAL_ENCODERS, SCHEMA_VERSION, STATS, WEIGHTS, CheckpointError, check_meta
from stereopatch.core.config import PolicyConfig, to_dict
from stereopatch.core.normalize import NormStats, resolve_mode
from stereopatch.core.validation import DataError

PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")
EMA_PREFIX = "ema."

_PICKLE_WHY = ("StereoPatch never unpickles a policy checkpoint: loading a pickle runs arbitrary code from the "
               "file. Policy checkpoints are directories with model.safetensors, config.json and stats.json "
               "(written by stereopatch.checkpoint.store.save_policy).")


_HASH_CACHE: dict[tuple[str, int, int], str] = {}
_HASH_CACHE_ENTRIES = 256  # the newest (path, size, mtime) hashes kept; every save adds one


def sha256_file(path: str | Path, chunk: int = 1 << 20, cache: bool = False) -> str:
    """Hex sha256 of a file. ``cache``: remember it per (path, size, mtime), so that periodic saves
    and reloads of a policy with large real-encoder weights do not re-hash unchanged files."""
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)
    if cache and key in _HASH_CACHE:
        return _HASH_CACHE[key]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    digest = h.hexdigest()
    if cache:
        _HASH_CACHE[key] = digest
        while len(_HASH_CACHE) > _HASH_CACHE_ENTRIES:  # oldest first (insertion order)
            del _HASH_CACHE[next(iter(_HASH_CACHE))]
    return digest


# ----------------------------------------------------------------------------------------------
# encoders


def _branches(cfg: PolicyConfig) -> dict[str, Any]:
    """The encoder configs the perception variant actually uses: ``{"rgb": EncoderConfig, ...}``."""
    from stereopatch.model.perception import uses_encoders

    use_rgb, use_depth = uses_encoders(cfg.perception.variant)
    out = {}
    if use_rgb:
        out["rgb"] = cfg.perception.rgb
    if use_depth:
        out["depth"] = cfg.perception.depth
    return out


def encoder_weight_files(enc_cfg: Any) -> list[Path]:
    """The weight files a real encoder config reads (DINOv3: the model directory's config.json and
    safetensors; DeFM: the ``.pth``); raises FileNotFoundError with the encoder's own fetch hint."""
    path = enc_cfg.path
    if enc_cfg.kind == "dinov3":
        from stereopatch.encoders.dinov3 import check_model_dir

        d = Path(check_model_dir(path))
        files = [d / "config.json"] + sorted(d.glob("*.safetensors")) + sorted(d.glob("*.safetensors.index.json"))
        return [f for f in files if f.is_file()]
    if enc_cfg.kind == "defm":
        from stereopatch.encoders.defm import missing_weights_message, resolve_spec

        spec = resolve_spec(enc_cfg.variant)
        p = Path(path) / spec.file_name if path and os.path.isdir(path) else Path(path or "")
        if not path or not p.is_file():
            raise FileNotFoundError(missing_weights_message(spec, path))
        return [p]
    if enc_cfg.kind in ("dinov2s", "dinov2s_depth"):  # the extracted safetensors (made from the wheel if absent)
        from stereopatch.encoders.dinov2 import dinov2s_weights

        return [dinov2s_weights(path)]
    return []


def _encoder_record(branch: str, enc_cfg: Any, module: Any) -> dict[str, Any]:
    rec = {"kind": enc_cfg.kind, "class": type(module).__name__, "out_dim": int(module.out_dim),
           "patch": int(module.patch), "n_prefix": int(module.n_prefix)}
    if enc_cfg.kind in REAL_ENCODERS:
        files = encoder_weight_files(enc_cfg)
        rec["path"] = str(Path(enc_cfg.path or files[0]).resolve())
        rec["files"] = {str(f.resolve()): {"sha256": sha256_file(f, cache=True), "bytes": f.stat().st_size}
                        for f in files}
        rec["weights"] = "external"
    else:
        rec["seed"] = int(enc_cfg.seed)
        rec["weights"] = WEIGHTS
    return rec


def _check_encoders(cfg: PolicyConfig, meta: dict[str, Any], verify: bool, only: str | None = None) -> None:
    """Every real encoder's weight files exist and (with ``verify``) hash as recorded."""
    records = meta.get("encoders", {})
    for branch, enc in _branches(cfg).items():
        if enc.kind not in REAL_ENCODERS or (only is not None and branch != only):
            continue
        rec = records.get(branch)
        if not isinstance(rec, dict) or not isinstance(rec.get("files"), dict):
            raise CheckpointError(f"config.json names a {enc.kind} {branch} encoder but records no weight files or "
                                  f"hashes for it; the checkpoint cannot say which weights it was trained with")
        try:
            files = encoder_weight_files(enc)
        except (FileNotFoundError, ValueError) as e:
            raise CheckpointError(f"the checkpoint's {branch} encoder ({enc.kind}) needs weights that are absent. "
                                  f"{e} (Pass load_policy(..., encoder_paths={{'{branch}': PATH}}) if they live "
                                  f"elsewhere.)") from None
        if not verify:
            continue
        recorded = {Path(p).name: v.get("sha256") for p, v in rec["files"].items()}
        for f in files:
            want = recorded.get(f.name)
            if want is None:
                raise CheckpointError(f"{branch} encoder file {f} was not part of the weights the checkpoint was "
                                      f"saved with (recorded: {sorted(recorded)})")
            got = sha256_file(f, cache=True)
            if got != want:
                raise CheckpointError(f"{branch} encoder ({enc.kind}) weights changed since the checkpoint was "
                                      f"saved: {f} has sha256 {got[:16]}..., the checkpoint recorded {want[:16]}.... "
                                      f"Restore the original file (or pass verify=False to load anyway).")
        missing = sorted(set(recorded) - {f.name for f in files})
        if missing:
            raise CheckpointError(f"{branch} encoder ({enc.kind}) directory {enc.path} lacks {', '.join(missing)}, "
                                  f"which the checkpoint was saved with")


# ----------------------------------------------------------------------------------------------
# save


def _real_prefixes(policy: Any) -> list[str]:
    return [f"perception.{b}_encoder." for b, enc in _branches(policy.cfg).items() if enc.kind in REAL_ENCODERS]


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_policy(policy: Any, path: str | Path, *, training_state: bool = True) -> Path:
    """Write ``policy`` to the directory ``path`` (created; files replaced atomically one by one,
    config.json last). ``training_state=False`` keeps only the inference weights (for DP: the EMA
    weights stored under the plain names), making the checkpoint half as large."""
    from safetensors.torch import save as st_save

    out = Path(path)
    if out.suffix.lower() in PICKLE_SUFFIXES:
        raise CheckpointError(f"{out}: a policy checkpoint is a directory, not a {out.suffix} file. {_PICKLE_WHY}")
    out.mkdir(parents=True, exist_ok=True)
    skip = _real_prefixes(policy)
    tensors: dict[str, torch.Tensor] = {}
    for k, v in policy.state_dict().items():
        if not any(k.startswith(p) for p in skip):
            tensors[k] = v.detach().cpu().contiguous().clone()
    ema = {k: v.detach().cpu().contiguous().clone() for k, v in policy.ema_state_dict().items()}
    ema_mode = "none"
    if ema and training_state:
        tensors.update({EMA_PREFIX + k: v for k, v in ema.items()})
        ema_mode = "separate"
    elif ema:
        tensors.update(ema)
        ema_mode = "merged"
    data = st_save(tensors, metadata={"format": FORMAT, "schema_version": str(SCHEMA_VERSION)})
    _atomic_write_bytes(out / WEIGHTS, data)
    _atomic_write_bytes(out / STATS, (_json.dumps(policy.stats.to_dict(), indent=2) + "\n").encode())
    encoders = {}
    for branch, enc_cfg in _branches(policy.cfg).items():
        encoders[branch] = _encoder_record(branch, enc_cfg, getattr(policy.perception, f"{branch}_encoder"))
    meta = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "stereopatch_version": __version__,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "policy": to_dict(policy.cfg),
        "encoders": encoders,
        "weights": {"file": WEIGHTS, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
                    "tensors": len(tensors), "ema": ema_mode, "training_state": bool(training_state)},
        "parameters": policy.parameter_counts(),
        "ema_step": int(getattr(policy, "ema_step", 0)),
        "head": {"kind": policy.head_kind, "chunk": policy.chunk, "horizon": policy.horizon,
                 "action_offset": policy.action_offset},
    }
    _atomic_write_bytes(out / CONFIG, (_json.dumps(meta, indent=2) + "\n").encode())
    return out


# ----------------------------------------------------------------------------------------------
# load


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """The checkpoint directory named by ``path`` (a file inside it is accepted); refuses pickles and
    names missing files."""
    p = Path(path)
    if p.suffix.lower() in PICKLE_SUFFIXES and not p.is_dir():
        raise CheckpointError(f"{p} is a pickle-based PyTorch file ({p.suffix}), refused as a policy checkpoint. "
                              f"{_PICKLE_WHY}")
    if p.is_file():
        if p.name in (WEIGHTS, CONFIG, STATS):
            p = p.parent
        else:
            raise CheckpointError(f"{p} is a file; a policy checkpoint is a directory holding {WEIGHTS}, {CONFIG} "
                                  f"and {STATS}")
    if not p.exists():
        raise CheckpointError(f"no checkpoint at {p}: the directory does not exist", kind="missing")
    if not p.is_dir():
        raise CheckpointError(f"{p} is not a directory")
    missing = [n for n in (WEIGHTS, CONFIG, STATS) if not (p / n).is_file()]
    if missing:
        pickles = sorted(f.name for f in p.iterdir() if f.suffix.lower() in PICKLE_SUFFIXES)
        if WEIGHTS in missing and pickles:
            raise CheckpointError(f"{p} holds {', '.join(pickles)} but no {WEIGHTS}: pickle files are refused as "
                                  f"policy checkpoints. {_PICKLE_WHY}")
        raise CheckpointError(f"checkpoint {p} is incomplete: missing {', '.join(missing)} (a policy checkpoint "
                              f"holds {WEIGHTS}, {CONFIG} and {STATS}, all written by save_policy)")
    return p


def _read_json(path: Path) -> Any:
    try:
        return _json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, _json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is not valid JSON ({e}); the file is truncated or corrupted") from None


def read_meta(path: str | Path) -> tuple[Path, dict[str, Any], PolicyConfig]:
    """``(dir, config.json dict, PolicyConfig)`` after validating config.json
    (``checkpoint_format.check_meta``: format, schema version, every field's type and range)."""
    d = resolve_checkpoint_dir(path)
    meta = _read_json(d / CONFIG)
    return d, meta, check_meta(meta, d / CONFIG)


def read_stats(d: Path, cfg: PolicyConfig | None = None) -> NormStats:
    """stats.json as NormStats (validated: see ``normalize``); with ``cfg``, its dimensions must be the
    policy's ``state_dim`` / ``action_dim``."""
    try:
        stats = NormStats.from_dict(_read_json(d / STATS))
    except CheckpointError:
        raise
    except DataError as e:
        raise CheckpointError(e.problem, file=d / STATS, field=e.field) from None
    if cfg is not None:
        for k, want in (("state", cfg.state_dim), ("action", cfg.action_dim)):
            got = getattr(stats, k).dim
            if got != want:
                raise CheckpointError(f"statistics of {got} dimensions, but the policy config's {k}_dim is {want}",
                                      file=d / STATS, field=k)
    return stats


def read_weight_header(d: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    """``{name: (shape, dtype)}`` from model.safetensors' header, without reading the tensors."""
    from safetensors import safe_open

    f = d / WEIGHTS
    try:
        out = {}
        with safe_open(str(f), framework="pt") as sf:
            for k in sf.keys():
                sl = sf.get_slice(k)
                out[k] = (tuple(sl.get_shape()), str(sl.get_dtype()))
        return out
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise CheckpointError(f"{f} is not a readable safetensors file ({type(e).__name__}: {e}); it is "
                              f"truncated or corrupted. Re-save the policy or restore the file.") from None


def _check_tensors(expected: dict[str, tuple[int, ...]], found: dict[str, tuple[tuple[int, ...], str]],
                   d: Path) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    shapes = sorted(f"{k}: file {found[k][0]}, config builds {expected[k]}" for k in expected
                    if k in found and tuple(found[k][0]) != tuple(expected[k]))
    if not (missing or unexpected or shapes):
        return
    lines = [f"{d / WEIGHTS} does not match the model that {CONFIG} describes:"]
    for title, items in (("shape mismatches", shapes), ("missing tensors", missing),
                         ("unexpected tensors", unexpected)):
        if items:
            shown = items[:20] + ([f"... and {len(items) - 20} more"] if len(items) > 20 else [])
            lines.append(f"  {title} ({len(items)}): " + "; ".join(shown))
    lines.append("The weights and the config come from different policies (or one of them was edited).")
    raise CheckpointError("\n".join(lines))


class _RecordedEncoder(torch.nn.Module):
    """Stands in for a real encoder when only the shapes matter (``describe``): the width, patch and
    prefix its config.json record gives, no weights."""

    def __init__(self, grid: tuple[int, int], rec: dict[str, Any]):
        super().__init__()
        self.grid = (int(grid[0]), int(grid[1]))
        self.out_dim, self.patch = int(rec["out_dim"]), int(rec.get("patch", 16))
        self.n_prefix = int(rec.get("n_prefix", 0))


def _build(cfg: PolicyConfig, stats: NormStats, meta: dict[str, Any], d: Path, *, stand_ins: bool = False):
    """The Policy ``cfg`` describes (weights not loaded). ``stand_ins``: real encoders replaced by
    ``_RecordedEncoder`` (None when a record lacks the width)."""
    from stereopatch.model.policy import Policy

    kw = {}
    if stand_ins:
        for b, enc in _branches(cfg).items():
            if enc.kind in REAL_ENCODERS:
                rec = meta["encoders"][b]
                if "out_dim" not in rec:
                    return None
                kw[f"{b}_encoder"] = _RecordedEncoder(cfg.perception.grid, rec)
    try:
        with torch.random.fork_rng(devices=[]):  # building initialises weights that are overwritten next
            return Policy(cfg, stats, **kw)
    except ValueError as e:
        raise CheckpointError(f"the policy it describes cannot be built: {e}", file=d / CONFIG) from None


def _expected_tensors(policy: Any, meta: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` that model.safetensors must hold for ``policy`` (real encoders excluded)."""
    skip = _real_prefixes(policy)
    out = {k: tuple(v.shape) for k, v in policy.state_dict().items() if not any(k.startswith(p) for p in skip)}
    if meta["weights"]["ema"] == "separate":
        out.update({EMA_PREFIX + k: tuple(v.shape) for k, v in policy.ema_state_dict().items()})
    return out


def _check_encoder_identity(policy: Any, meta: dict[str, Any], d: Path) -> None:
    """Each built encoder has the width, patch and prefix its config.json record names."""
    for b in _branches(policy.cfg):
        rec, mod = meta["encoders"][b], getattr(policy.perception, f"{b}_encoder")
        for k in ("out_dim", "patch", "n_prefix"):
            if k in rec and int(getattr(mod, k)) != rec[k]:
                raise CheckpointError(f"{rec[k]}, but the {b} encoder built from the config has {k} "
                                      f"{int(getattr(mod, k))}", file=d / CONFIG, field=f"encoders.{b}.{k}")


def load_policy(path: str | Path, *, encoder_paths: dict[str, str] | None = None, verify: bool = True,
                device: str | torch.device | None = None):
    """Load a policy saved by ``save_policy``; everything is validated before the model is built.

    ``encoder_paths`` ({"rgb": ..., "depth": ...}) relocates real encoders' weights (their sha256
    must still match); ``verify=False`` skips the sha256 checks (weights and encoders). Returns the
    Policy in eval mode on ``device`` (default CPU).
    """
    from safetensors.torch import load_file

    d, meta, cfg = read_meta(path)
    for branch, p in (encoder_paths or {}).items():
        if branch not in ("rgb", "depth"):
            raise CheckpointError(f"encoder_paths: unknown branch {branch!r} (use 'rgb' or 'depth')")
        enc = getattr(cfg.perception, branch)
        cfg = dataclasses.replace(cfg, perception=dataclasses.replace(
            cfg.perception, **{branch: dataclasses.replace(enc, path=str(p))}))
    stats = read_stats(d, cfg)
    header = read_weight_header(d)
    if verify and sha256_file(d / WEIGHTS) != meta["weights"]["sha256"]:
        raise CheckpointError(f"{d / WEIGHTS} does not match the sha256 recorded in {CONFIG}: the file was "
                              f"corrupted or replaced after saving (pass verify=False to load it anyway)")
    _check_encoders(cfg, meta, verify)
    policy = _build(cfg, stats, meta, d)
    _check_encoder_identity(policy, meta, d)
    ema_mode = meta["weights"]["ema"]
    _check_tensors(_expected_tensors(policy, meta), header, d)
    try:
        tensors = load_file(str(d / WEIGHTS))
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{d / WEIGHTS} could not be read ({type(e).__name__}: {e}); it is truncated or "
                              f"corrupted") from None
    bad = sorted(k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all())
    if bad:
        raise CheckpointError(f"{d / WEIGHTS} holds non-finite values (NaN/inf) in {', '.join(bad[:10])}")
    ema = {k[len(EMA_PREFIX):]: tensors.pop(k) for k in list(tensors) if k.startswith(EMA_PREFIX)}
    policy.load_state_dict(tensors, strict=False)
    if policy.has_ema:
        policy.load_ema_state_dict(ema if ema_mode == "separate" else None, step=int(meta.get("ema_step", 0)))
    policy.eval()
    return policy.to(device) if device is not None else policy


# ----------------------------------------------------------------------------------------------
# `stereopatch checkpoint info`


def describe(path: str | Path) -> dict[str, Any]:
    """A JSON-ready summary of a checkpoint without loading its weights: config summary, parameter
    counts, encoders (with weight-file status), stats, weights file facts, and ``problems`` (empty
    exactly when ``load_policy`` would load it: the model is built, with real encoders stood in for
    by their recorded widths, and its tensor shapes are compared with model.safetensors' header).
    Raises CheckpointError when config.json, stats.json or the safetensors header is unreadable or
    invalid (nothing can be described then)."""
    d, meta, cfg = read_meta(path)
    stats = read_stats(d)
    header = read_weight_header(d)
    problems: list[str] = []
    if sha256_file(d / WEIGHTS) != meta["weights"]["sha256"]:
        problems.append(f"{WEIGHTS} does not match its recorded sha256")
    encoders = {}
    for branch, rec in meta["encoders"].items():
        r = dict(rec)
        if rec.get("kind") in REAL_ENCODERS:
            try:
                _check_encoders(cfg, meta, verify=True, only=branch)
                r["status"] = "ok"
            except CheckpointError as e:
                r["status"] = "problem"
                problems.append(str(e))
        else:
            r["status"] = "in model.safetensors"
        encoders[branch] = r
    try:
        read_stats(d, cfg)
        policy = _build(cfg, stats, meta, d, stand_ins=True)
        if policy is not None:
            _check_tensors(_expected_tensors(policy, meta), header, d)
    except CheckpointError as e:
        problems.append(str(e))
    n_stored = sum(_numel(s) for s, _ in header.values())
    p = cfg.perception
    head_cfg = to_dict(cfg.act if cfg.head == "act" else cfg.dp)
    return {
        "path": str(d),
        "name": cfg.name,
        "schema_version": meta["schema_version"],
        "stereopatch_version": meta.get("stereopatch_version"),
        "created_utc": meta.get("created_utc"),
        "head": cfg.head,
        "head_config": head_cfg,
        "perception": {"variant": p.variant, "grid": list(p.grid), "image_size": list(p.image_size),
                       "fusion_width": p.fusion.width, "fusion_blocks": p.fusion.blocks},
        "state_dim": cfg.state_dim, "action_dim": cfg.action_dim, "chunk": cfg.chunk,
        "n_obs_steps": cfg.n_obs_steps, "n_action_steps": cfg.n_action_steps,
        "temporal_ensemble": cfg.temporal_ensemble, "normalization": cfg.normalization,
        "normalization_mode": resolve_mode(cfg.normalization, cfg.head),
        "horizon": meta.get("head", {}).get("horizon"),
        "parameters": meta.get("parameters", {}),
        "weights": dict(meta.get("weights", {}), stored_tensors=len(header), stored_values=n_stored),
        "ema_step": meta.get("ema_step", 0),
        "encoders": encoders,
        "stats": stats.to_dict(),
        "problems": problems,
    }


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n
