"""``stereopatch train``: the command line generated from the config tree, then
:func:`stereopatch.training.train.train`.

The flags are the fields of the config dataclasses (``stereopatch.core.config``), named by their
place in one tree:

- the policy's own fields at the top (``--head``, ``--chunk``, ``--n-obs-steps``, ``--name``, ...),
  with the perception's beside them (``--variant``, ``--grid``, ``--image-size``) and its parts by
  name: ``--rgb.*``, ``--depth.*``, ``--fusion.*``; then ``--wrist.*``, ``--act.*``, ``--dp.*``;
- the training recipe (``TrainConfig``) under ``--train.*``;
- the command's own options (``COMMAND_OPTIONS``: ``--data``, ``--out``, ``--preset``, ``--config``, ...),
  which are not config fields.

A preset is a named base: ``--preset paper`` (or ``--config FILE``) picks the starting tree, resolved
for ``--head``, and every other flag overrides one field of it; ``--help`` shows the defaults of the
base it was given (``stereopatch train --preset paper --head dp --help``). ``stereopatch presets``
prints the same tree. No default is written here: each is the dataclass field's, or the preset's.

The flags of the previous release (``--act-d-model``, ``--fusion-width``, ``--steps``, ...,
``OLD_FLAGS``) still work until the next release; each is rewritten to the flag it names before the
parse. :func:`train_cli` takes the same old names as keywords (the form studies' ``[train]`` tables
use). Nothing heavy is imported at module level, so ``--help`` answers without loading torch.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Optional, Sequence

import tyro

from stereopatch.core.config import (PRESETS, ConfigError, PerceptionConfig, PolicyConfig, TrainConfig, from_dict,
                                     get_preset, to_dict, train_preset, with_head)
from stereopatch.core.validation import DataError

# ----------------------------------------------------------------------------------------------
# the tree

_FLAT = tyro.conf.arg(name="")  # a nested config whose fields sit one level up (no prefix of its own)
_PERCEPTION = {f.name: f for f in dataclasses.fields(PolicyConfig)}["perception"]


@dataclass(frozen=True)
class _PolicyFlags(PolicyConfig):
    """A whole policy: perception + wrist + state embedding + head."""

    # the perception's fields sit beside the policy's: --variant, --grid, --fusion.width, --rgb.path
    perception: Annotated[PerceptionConfig, _FLAT] = field(default_factory=_PERCEPTION.default_factory)


@dataclass(frozen=True)
class TrainArgs:
    """Train a policy on native episodes (behaviour cloning with the head's native loss)."""

    data: tuple[str, ...]
    """episode folder(s) (each holding episode directories, e.g. from ``stereopatch collect``)."""
    out: str
    """run directory; it becomes a policy checkpoint (``--resume`` continues it)."""
    policy: Annotated[_PolicyFlags, _FLAT]
    train: TrainConfig
    """the training recipe (default: the preset's)."""
    preset: str = "compact"
    """the named base the other flags override: compact, paper, pretrained, pretrained_vitdepth
    (``stereopatch presets``, docs/fidelity.md)."""
    config: Optional[str] = None
    """a config.json (a PolicyConfig, or a run's run.json) to start from instead of the preset."""
    resume: bool = False
    """continue the run in ``--out`` from its last checkpoint."""
    cache_dir: Optional[str] = None
    """feature-cache root (default: $STEREOPATCH_FEATURE_CACHE or ~/.cache/stereopatch/features)."""
    threads: Optional[int] = None
    """torch CPU threads (default: torch's choice; 1 is fastest on a busy machine)."""
    quiet: bool = False
    """no progress bars."""
    device: str = "auto"
    """auto, cpu, cuda, cuda:N or mps (under torchrun: cuda means cuda:LOCAL_RANK)."""
    compile: bool = False
    """torch.compile the trainable forward (helps on GPUs; see docs/fidelity.md)."""


# the command's own options: what it trains on, where it writes, how it runs; not config fields
COMMAND_OPTIONS: tuple[str, ...] = ("data", "out", "preset", "config", "resume", "cache_dir", "threads", "quiet",
                                    "device", "compile")

# the flags of the previous release -> the flags they now are (until the next release). --token-pool
# sets both heads' pooling; --cache / --no-cache are --train.use-cache / --train.no-use-cache.
OLD_FLAGS: dict[str, tuple[str, ...]] = {
    "steps": ("train.steps",), "batch_size": ("train.batch_size",), "lr": ("train.lr",), "seed": ("train.seed",),
    "cache": ("train.use_cache",), "val_fraction": ("train.val_fraction",), "ckpt_every": ("train.ckpt_every",),
    "val_every": ("train.val_every",), "log_every": ("train.log_every",), "state_noise": ("train.state_noise",),
    "state_dropout": ("train.state_dropout",),
    "token_pool": ("act.token_pool", "dp.token_pool"),
    "dp_down_dims": ("dp.down_dims",), "dp_step_embed_dim": ("dp.step_embed_dim",),
    "dp_obs_encoder": ("dp.obs_encoder",), "dp_keypoints": ("dp.keypoints",),
    "dp_inference_steps": ("dp.inference_steps",), "dp_clip_sample": ("dp.clip_sample",),
    "act_d_model": ("act.d_model",), "act_nheads": ("act.nheads",), "act_enc_layers": ("act.enc_layers",),
    "act_dec_layers": ("act.dec_layers",), "act_ffn_dim": ("act.ffn_dim",),
    "fusion_width": ("fusion.width",), "fusion_bias_slope": ("fusion.bias_init_slope",),
    "dinov3": ("rgb.path",), "defm": ("depth.path",),
}

# config fields whose flag is the same as before (no alias needed); with OLD_FLAGS and COMMAND_OPTIONS
# these are the keywords of train_cli
SAME_FLAGS: tuple[str, ...] = ("variant", "head", "name", "chunk", "grid", "n_obs_steps", "n_action_steps")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def old_flags_help() -> str:
    """The help's line on the old flags."""
    pairs = ", ".join(f"{_flag(old)} = {' + '.join(_flag(n) for n in new)}" for old, new in OLD_FLAGS.items())
    return (f"Old flags still work until the next release: {pairs}; --no-cache = --train.no-use-cache "
            f"(underscore spellings such as --act_d_model too).")


def field_path(name: str) -> tuple[str, ...]:
    """A flag's config field as attribute path from (PolicyConfig or TrainConfig): ``fusion.width``
    -> ``("perception", "fusion", "width")``, ``train.steps`` -> ``("train", "steps")``; raises
    KeyError for a name that is no config field."""
    parts = tuple(name.replace("-", "_").split("."))
    if parts[0] == "train":
        root, cls, rest = ("train",), TrainConfig, parts[1:]
    elif parts[0] in {f.name for f in dataclasses.fields(PerceptionConfig)}:
        root, cls, rest = ("perception",), PerceptionConfig, parts
    else:
        root, cls, rest = (), PolicyConfig, parts
    for i, p in enumerate(rest):
        hints = typing.get_type_hints(cls)
        if p not in hints or (i < len(rest) - 1) != dataclasses.is_dataclass(hints[p]):
            raise KeyError(f"{name!r} is no config field")
        cls = hints[p]
    return root + rest


def field_type(name: str) -> Any:
    """The type hint of a flag's config field (``fusion.width`` -> int)."""
    path = field_path(name)
    cls: Any = TrainConfig if path[0] == "train" else PolicyConfig
    for p in path[1:] if path[0] == "train" else path:
        cls = typing.get_type_hints(cls)[p]
    return cls


# ----------------------------------------------------------------------------------------------
# the base a preset (or a config file) gives, and the overrides on top


def base_config(preset: str = "compact", config: str | None = None, head: str | None = None,
                variant: str | None = None, name: str | None = None, chunk: int | None = None,
                n_action_steps: int | None = None) -> tuple[PolicyConfig, TrainConfig]:
    """The tree the flags override: ``preset`` (or the PolicyConfig in ``config``) resolved for
    ``head`` (default: the base's own head), named ``<variant>_<head>`` unless ``name`` is given,
    and the preset's training recipe. With ``chunk`` given and ``n_action_steps`` not, the executed
    actions are capped at the chunk (the base keeps at most ``chunk``)."""
    recipe = train_preset(preset)  # an unknown preset is refused here, with the known names
    if config:
        raw = json.loads(Path(config).read_text())
        cfg = from_dict(PolicyConfig, raw.get("policy", None) or raw)
        cfg = with_head(cfg, head or cfg.head, n_obs_steps=cfg.n_obs_steps if cfg.head == "dp" else 1)
    else:
        cfg = get_preset(preset, head=head or PRESETS[preset].head)
    over: dict[str, Any] = {"name": name or f"{variant or cfg.perception.variant}_{cfg.head}"}
    if chunk is not None and int(chunk) >= 1 and n_action_steps is None:
        over["n_action_steps"] = min(cfg.n_action_steps, int(chunk))
    return dataclasses.replace(cfg, **over), recipe


def _apply(obj: Any, tree: dict[str, Any]) -> Any:
    """``obj`` with the values of ``tree`` (nested by field); each object replaced once, with all its
    new fields together (``chunk`` and ``n_action_steps`` are checked against each other)."""
    return dataclasses.replace(obj, **{k: _apply(getattr(obj, k), v) if isinstance(v, dict) else v
                                       for k, v in tree.items()})


def override(cfg: PolicyConfig, tc: TrainConfig, values: dict[str, Any]) -> tuple[PolicyConfig, TrainConfig]:
    """``values`` (flag names without dashes, ``act.d_model`` or ``train.steps``) applied to the tree;
    each config validates itself (``ConfigError`` naming the field)."""
    trees: dict[str, dict[str, Any]] = {"policy": {}, "train": {}}
    for name, v in values.items():
        path = field_path(name)
        node = trees["train"] if path[0] == "train" else trees["policy"]
        for p in path[1:-1] if path[0] == "train" else path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = v
    return _apply(cfg, trees["policy"]), _apply(tc, trees["train"])


def check_resolved(cfg: PolicyConfig) -> PolicyConfig:
    """Checks across fields the dataclasses leave to the command: ACT conditions on one step."""
    if cfg.head == "act" and cfg.n_obs_steps != 1:
        raise DataError("ACT conditions on the current observation only (1 step); use --head dp for several steps",
                        field="--n-obs-steps")
    return cfg


# ----------------------------------------------------------------------------------------------
# the command line


@dataclass(frozen=True)
class Resolved:
    """A parsed ``stereopatch train`` command: the policy and training configs and the options."""

    policy: PolicyConfig
    train: TrainConfig
    options: dict[str, Any]


def rewrite_old_flags(argv: Sequence[str]) -> list[str]:
    """The previous release's flags rewritten to the tree's (``--act-d-model 64`` -> ``--act.d-model
    64``, ``--token-pool 1`` -> ``--act.token-pool 1 --dp.token-pool 1``); every other token kept."""
    out: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        tok = args[i]
        i += 1
        if not tok.startswith("--") or "." in tok.split("=", 1)[0]:
            out.append(tok)
            continue
        flag, eq, val = tok[2:].partition("=")
        key = flag.replace("-", "_")
        if key == "no_cache":
            out.append("--train.no-use-cache")
            continue
        if key not in OLD_FLAGS:
            out.append(tok)
            continue
        new = OLD_FLAGS[key]
        if key == "cache":
            out.append("--train.use-cache")
            continue
        if key == "dp_clip_sample":  # it took True / False / None
            if not eq and i < len(args) and not args[i].startswith("--"):
                val, i = args[i], i + 1
            if val.lower() in ("true", "false"):
                out.append("--dp.clip-sample" if val.lower() == "true" else "--dp.no-clip-sample")
            elif val and val != "None":
                out += ["--dp.clip-sample", val]  # tyro refuses it with the choices
            continue
        if len(new) == 1:
            out.append(_flag(new[0]) + (f"={val}" if eq else ""))
            continue
        if not eq and i < len(args) and not args[i].startswith("--"):  # one value, given to each flag
            val, i, eq = args[i], i + 1, "="
        for n in new:
            out += [_flag(n), val] if eq else [_flag(n)]
    return out


def _preparse(argv: Sequence[str]) -> dict[str, Any]:
    """The flags the base depends on (the full parse follows on that base)."""
    p = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for f in ("--preset", "--config", "--head", "--variant", "--name", "--chunk", "--n-action-steps"):
        p.add_argument(f, dest=f[2:].replace("-", "_"), default=None)
    ns, _ = p.parse_known_args(list(argv))
    kw = dict(vars(ns))
    if kw["head"] not in ("act", "dp"):
        kw["head"] = None  # the full parse refuses it, with the choices
    for k in ("chunk", "n_action_steps"):
        try:
            kw[k] = int(kw[k]) if kw[k] is not None and int(kw[k]) >= 1 else None
        except ValueError:
            kw[k] = None
    kw["preset"] = kw["preset"] or "compact"
    return kw


def _flag_error(e: ConfigError) -> DataError:
    """A config's refusal named by its flag (``--act.d-model: ...``) where the flag is unambiguous."""
    prefix = {"PolicyConfig": "", "PerceptionConfig": "", "FusionConfig": "fusion", "WristConfig": "wrist",
              "ACTConfig": "act", "DPConfig": "dp", "TrainConfig": "train"}.get(e.owner or "")
    if prefix is None or not e.field:
        return e
    return DataError(e.problem, field=_flag(".".join(p for p in (prefix, e.field) if p)), file=e.file)


def resolve_args(argv: Sequence[str], prog: str = "stereopatch train") -> Resolved:
    """Parse a ``stereopatch train`` command line (old flags included) into the configs it trains
    with; builds nothing. ``--help`` prints the tree with the base's defaults and exits."""
    argv = rewrite_old_flags(argv)
    pre = _preparse(argv)
    try:
        cfg, tc = base_config(**pre)
        default = TrainArgs(data=tyro.MISSING, out=tyro.MISSING, policy=_PolicyFlags(**_fields(cfg)), train=tc,
                            preset=pre["preset"])
        a = tyro.cli(TrainArgs, args=argv, prog=prog, default=default,
                     description=f"{TrainArgs.__doc__}\n\n{_RUN_NOTE}\n\n{old_flags_help()}")
        cfg = check_resolved(PolicyConfig(**_fields(a.policy)))
    except ConfigError as e:
        raise _flag_error(e) from None
    options = {n: getattr(a, n) for n in COMMAND_OPTIONS}
    options["data"] = list(options["data"])
    return Resolved(cfg, a.train, options)


_RUN_NOTE = ("Run it under torchrun --nproc-per-node N -m stereopatch.cli train ... for data-parallel training on "
             "N GPUs (or N CPU processes); --train.batch-size is then the global batch. --preset (or --config) is the "
             "base every other flag overrides: --help after them shows that base's defaults.")


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(PolicyConfig)}


def main(argv: Sequence[str], prog: str = "stereopatch train") -> int:
    """``stereopatch train ARGS``: resolve the command line, then train."""
    return run(resolve_args(argv, prog))


def run(r: Resolved) -> int:
    """Train with resolved configs (``--device`` is checked before any file is read)."""
    from stereopatch.core.device import resolve_device

    o = r.options
    resolve_device(o["device"])
    import torch

    from stereopatch.training.train import train

    if o["threads"]:
        torch.set_num_threads(int(o["threads"]))
    res = train(r.policy, o["data"], o["out"], r.train, resume=o["resume"], cache_dir=o["cache_dir"],
                progress=not o["quiet"], device=o["device"], compile=o["compile"])
    if int(os.environ.get("RANK", "0") or 0) == 0:
        print(json.dumps({k: v for k, v in res.items() if k != "log"}))
    return 0


# ----------------------------------------------------------------------------------------------
# the keyword form (studies' [train] tables): the old flat names, no defaults of its own


def resolve_keywords(data: Sequence[str], out: str, **kw: Any) -> Resolved:
    """``train_cli``'s keywords resolved the way the command line resolves the same flags."""
    unknown = sorted(set(kw) - set(_KEYWORDS))
    if unknown:
        raise TypeError(f"unknown train option(s) {unknown}; known: {', '.join(sorted(_KEYWORDS))}")
    kw = {k: v for k, v in kw.items() if v is not None}
    base = {k: kw.get(k) for k in ("config", "head", "variant", "name", "chunk", "n_action_steps")}
    try:
        cfg, tc = base_config(preset=kw.get("preset", "compact"), **base)
        values: dict[str, Any] = {}
        for k, v in kw.items():
            if k in SAME_FLAGS:
                values[k] = v
            elif k in OLD_FLAGS:
                for n in OLD_FLAGS[k]:
                    values[n] = tuple(v) if isinstance(v, list) else v
        cfg, tc = override(cfg, tc, values)
        cfg = check_resolved(cfg)
    except ConfigError as e:
        raise _flag_error(e) from None
    options = {n: kw.get(n, _OPTION_DEFAULTS[n]) for n in COMMAND_OPTIONS if n not in ("data", "out")}
    return Resolved(cfg, tc, {"data": [str(d) for d in data], "out": str(out), **options})


def train_cli(data: Sequence[str], out: str, **kw: Any) -> int:
    """Train a policy with ``stereopatch train``'s options given as keywords, under their flat names
    (``steps``, ``batch_size``, ``act_d_model``, ``fusion_width``, ``token_pool``, ... and the command
    options); an option left out (or None) keeps the base's value. Returns the exit status."""
    return run(resolve_keywords(data, out, **kw))


def resolve_cli_config(cfg: PolicyConfig, *, variant: str, name: str | None = None, **kw: Any) -> PolicyConfig:
    """The policy keywords of :func:`train_cli` (``chunk``, ``grid``, ``act_d_model``, ...) applied to
    ``cfg`` as the command line applies them (None keeps the value)."""
    kw = {k: v for k, v in kw.items() if v is not None}
    values: dict[str, Any] = {"variant": variant, "name": name or f"{variant}_{cfg.head}"}
    if "chunk" in kw and "n_action_steps" not in kw and int(kw["chunk"]) >= 1:
        values["n_action_steps"] = min(cfg.n_action_steps, int(kw["chunk"]))
    for k, v in kw.items():
        if k in SAME_FLAGS:
            values[k] = v
        elif k in OLD_FLAGS and not OLD_FLAGS[k][0].startswith("train."):
            for n in OLD_FLAGS[k]:
                values[n] = tuple(v) if isinstance(v, list) else v
        else:
            raise TypeError(f"{k!r} is no policy option of stereopatch train")
    cfg, _ = override(cfg, TrainConfig(), values)
    return check_resolved(cfg)


def _keywords() -> dict[str, Any]:
    """train_cli's keywords and their types (from the config fields; command options from TrainArgs'
    declaration), for callers that check options before a run (studies)."""
    out: dict[str, Any] = {}
    for k in SAME_FLAGS:
        out[k] = field_type(k)
    for k, new in OLD_FLAGS.items():
        out[k] = field_type(new[0])
    out.update(_OPTION_TYPES)
    return out


_TRAIN_ARGS = {f.name: f for f in dataclasses.fields(TrainArgs)}
# the command options as keywords: TrainArgs' types and defaults
_OPTION_TYPES: dict[str, Any] = {k: t for k, t in typing.get_type_hints(TrainArgs).items()
                                 if k in COMMAND_OPTIONS and k not in ("data", "out")}
_OPTION_DEFAULTS: dict[str, Any] = {k: _TRAIN_ARGS[k].default for k in _OPTION_TYPES}
_KEYWORDS = _keywords()


def _signatures() -> None:
    """Give train_cli and resolve_cli_config the signatures of their keywords (inspect and typing see
    every option, each defaulting to None: the base's value)."""
    P = inspect.Parameter
    opt = {k: typing.Optional[t] for k, t in _KEYWORDS.items()}
    train_cli.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [P("data", P.POSITIONAL_OR_KEYWORD, annotation=list[str]), P("out", P.POSITIONAL_OR_KEYWORD, annotation=str)]
        + [P(k, P.KEYWORD_ONLY, default=None, annotation=t) for k, t in opt.items()], return_annotation=int)
    train_cli.__annotations__ = {"data": list[str], "out": str, **opt, "return": int}
    policy = {k: t for k, t in opt.items() if k in SAME_FLAGS or (k in OLD_FLAGS and not OLD_FLAGS[k][0].startswith("train."))}
    policy.pop("variant"), policy.pop("name"), policy.pop("head")
    resolve_cli_config.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [P("cfg", P.POSITIONAL_OR_KEYWORD, annotation=PolicyConfig), P("variant", P.KEYWORD_ONLY, annotation=str),
         P("name", P.KEYWORD_ONLY, default=None, annotation=typing.Optional[str])]
        + [P(k, P.KEYWORD_ONLY, default=None, annotation=t) for k, t in policy.items()], return_annotation=PolicyConfig)


_signatures()


# ----------------------------------------------------------------------------------------------
# the tree as data (``stereopatch presets``)


def flag_tree(cfg: PolicyConfig, tc: TrainConfig) -> dict[str, Any]:
    """The configs as the command line names them: the policy's fields and the perception's at the
    top, ``rgb`` / ``depth`` / ``fusion`` / ``wrist`` / ``act`` / ``dp`` / ``train`` as tables."""
    d = to_dict(cfg)
    d.update(d.pop("perception"))
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
    return {**scalars, **{k: v for k, v in d.items() if isinstance(v, dict)}, "train": to_dict(tc)}
