"""Study specifications: a TOML file naming a grid of cells, validated and expanded.

A study is a grid ``task x variant x head x coverage x seed``. Each cell is
collect (shared by every cell with the same data) -> train -> evaluate. Every stage is keyed by a
content hash of the configuration it depends on, so a re-run finds finished work by name:

- data key   = hash(task, preset, coverage, collect settings)
- train key  = hash(data key, variant, head, seed, train settings)
- cell key   = hash(train key, evaluation settings)

Changing only the evaluation (more episodes) reuses the trained policies; changing the steps
retrains; adding a variant adds cells and leaves the finished ones alone.

The file (every table but ``[study]`` is optional)::

    [study]
    name = "rq2_pick_place"
    task = "pick_place"              # a built-in task
    preset = "compact"               # policy + image preset
    variants = ["patch_mlp", "stereopatch"]
    heads = ["act"]
    seeds = [0]                      # training seeds

    [[coverage]]                     # one or more; pick_place: anchors used x demos per anchor
    anchors = 9
    demos_per_anchor = 2
    # stack_extract (no anchors): demos = 20

    [env]       render_samples = 0 (robosuite tasks only: the renderer's anti-aliasing; part of the data
                key, used by collection and evaluation alike; absent: keys as before)
    [collect]   seed = 0, noise = 1.0
    [train]     steps, batch_size, lr and any other option of ``stereopatch train``
    [eval]      seen = 40, heldout = 40 (pick_place) or episodes = 50; seed = 100000; chunk = 10;
                n_action_steps = N (optional: ``stereopatch eval --n-action-steps``, 1..the policies' chunk)
    [resources] collect_cpus, train_cpus, train_gpus ("auto" | 0 | 1), eval_cpus
    [retries]   max = 2                 # attempts per stage after the first
    [variant.NAME] policy = "ws://HOST:PORT"  # a served policy as variant NAME (nothing collected or
                                              # trained for it: its cells are evaluated only)

Every key is checked against its type and range before anything runs: ``[train]`` keys against
``stereopatch train``'s signature (types) and the ranges of the training recipe and of the policy
config they resolve into (``resolve_cli_config``, for every variant and head of the grid), seeds
against ``0..2**31-1``, resources against what the machine or the Ray cluster provides
(:func:`check_resources`, called by the runner). A refusal is one line naming the file and the key.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import re
import tomllib
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from stereopatch.core.config import PERCEPTION_VARIANTS, PRESETS
from stereopatch.core.validation import DataError, check_bool, check_choice, check_int, check_list, check_number, check_str

HEADS = ("act", "dp")
# pick_place anchor grid index = iy * 3 + ix; reduced coverage takes anchors in this order, so 4
# anchors are the corners, 5 add the centre, 9 are the whole grid.
ANCHOR_ORDER = (0, 2, 6, 8, 4, 1, 3, 5, 7)
N_ANCHORS = len(ANCHOR_ORDER)
ANCHOR_TASKS = ("pick_place",)


class SpecError(ValueError):
    """A study specification that cannot be run; the message names the problem."""


def content_hash(obj: Any) -> str:
    """A short, stable hash of JSON-able data (sorted keys), used as a folder name."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


@dataclass(frozen=True)
class Coverage:
    """Training coverage: which anchors (pick_place) and how many demonstrations of each."""

    anchors: tuple[int, ...] = ()  # anchor indices; empty for tasks without anchors
    demos_per_anchor: int = 0
    demos: int = 0  # total successful demonstrations

    @property
    def label(self) -> str:
        return f"{len(self.anchors)}x{self.demos_per_anchor}" if self.anchors else f"{self.demos}"

    def to_dict(self) -> dict[str, Any]:
        return {"anchors": list(self.anchors), "n_anchors": len(self.anchors),
                "demos_per_anchor": self.demos_per_anchor, "demos": self.demos, "label": self.label}


@dataclass(frozen=True)
class Cell:
    """One resolved cell of a study; every field is plain data (it is written to ``cell.json``)."""

    task: str
    preset: str
    variant: str
    head: str
    seed: int
    coverage: Coverage
    collect: dict[str, Any]
    train: dict[str, Any]
    eval: dict[str, Any]
    resources: dict[str, Any] = field(default_factory=dict)
    policy: str | None = None  # a policy server ws://HOST:PORT ([variant.NAME].policy): evaluated only
    env: dict[str, Any] = field(default_factory=dict)  # [env]: options of the task's environment

    def data_config(self) -> dict[str, Any]:
        d = {"task": self.task, "preset": self.preset, "coverage": self.coverage.to_dict(), "collect": self.collect}
        if self.env:  # without [env] the data key (and so every key) is what it always was
            d["env"] = self.env
        return d

    @property
    def data_key(self) -> str:
        return content_hash(self.data_config())

    def train_config(self) -> dict[str, Any]:
        if self.policy is not None:  # nothing is trained: the served policy is the cell's policy
            return {"variant": self.variant, "policy": self.policy}
        return {"data": self.data_key, "variant": self.variant, "head": self.head, "seed": self.seed,
                "train": self.train}

    @property
    def train_key(self) -> str:
        return content_hash(self.train_config())

    @property
    def key(self) -> str:
        return content_hash({"train": self.train_key, "eval": self.eval})

    @property
    def name(self) -> str:
        return f"{self.variant}-{self.head}-{self.coverage.label}-s{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.policy is None:  # cell.json of a trained cell is what it always was
            d.pop("policy")
        if not self.env:
            d.pop("env")
        d["coverage"] = self.coverage.to_dict()
        d.update(key=self.key, data_key=self.data_key, train_key=self.train_key, name=self.name)
        return d


@dataclass(frozen=True)
class Study:
    name: str
    cells: tuple[Cell, ...]
    retries: int
    raw: dict[str, Any]
    source: str = "spec"  # the spec file (or "spec"), named by errors found later (check_resources)


_TOP = {"study", "coverage", "collect", "train", "eval", "resources", "retries", "variant", "env"}
_ENV_ROBOSUITE = {"render_samples": 16}  # [env] key -> its largest value (robosuite tasks)
_STUDY = {"name", "task", "preset", "variants", "heads", "seeds"}
_COLLECT = {"seed", "noise", "depth"}
_EVAL = {"seen", "heldout", "episodes", "seed", "chunk", "n_action_steps"}
_RES = {"collect_cpus", "train_cpus", "train_gpus", "eval_cpus"}
_TRAIN_RESERVED = {"data", "out", "variant", "head", "seed", "resume", "quiet", "preset", "cache_dir", "name"}


def _unknown(where: str, got: dict[str, Any], known: set[str]) -> None:
    extra = sorted(set(got) - known)
    if extra:
        raise SpecError(f"{where}: unknown key(s) {', '.join(map(repr, extra))}; known: {', '.join(sorted(known))}")


def _int(where: str, v: Any, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise SpecError(f"{where}: expected an integer >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise SpecError(f"{where}: expected an integer <= {hi}, got {v!r}")
    return v


SEED_MAX = 2**31 - 1  # seeds (and seed + episodes) stay in the range every seeded library accepts


def _seed(where: str, v: Any, span: int = 1) -> int:
    """A seed in ``0..SEED_MAX`` whose ``span`` consecutive seeds stay in range too."""
    s = _int(where, v, 0)
    if s + span - 1 > SEED_MAX:
        raise SpecError(f"{where}: seeds {s}..{s + span - 1} go past {SEED_MAX}; pick a smaller seed")
    return s


def _checked(fn, v: Any, where: str, **kw: Any) -> Any:
    """A ``stereopatch.core.validation`` check whose DataError becomes a SpecError (same one-line text)."""
    try:
        return fn(v, where, **kw)
    except DataError as e:
        raise SpecError(str(e)) from None


def _list(where: str, v: Any) -> list:
    if isinstance(v, (str, int)):
        v = [v]
    if not isinstance(v, list) or not v:
        raise SpecError(f"{where}: expected a non-empty list, got {v!r}")
    return v


def train_options() -> set[str]:
    """Options of ``stereopatch train`` a spec's ``[train]`` table may set."""
    from stereopatch.training.cli import train_cli

    return set(inspect.signature(train_cli).parameters) - _TRAIN_RESERVED


def _typed(tp: Any, v: Any, where: str) -> None:
    """``v`` (a TOML value) checked against the type hint ``tp`` of a ``stereopatch train`` option."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        check_choice(v, where, typing.get_args(tp))
    elif origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            _typed(args[0], v, where)
    elif origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            items = check_list(v, where, min_length=1)
            for i, x in enumerate(items):
                _typed(args[0], x, f"{where}[{i}]")
        else:
            items = check_list(v, where, length=len(args))
            for i, (a, x) in enumerate(zip(args, items)):
                _typed(a, x, f"{where}[{i}]")
    elif origin is list:
        (a,) = typing.get_args(tp) or (Any,)
        for i, x in enumerate(check_list(v, where)):
            _typed(a, x, f"{where}[{i}]")
    elif tp is bool:
        check_bool(v, where)
    elif tp is int:
        check_int(v, where)
    elif tp is float:
        check_number(v, where)
    elif tp is str:
        check_str(v, where, nonempty=True)


def _device(v: str, where: str) -> None:
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", v.strip().lower()):
        raise DataError(f"{v!r} is not a device; known: auto, cpu, cuda, cuda:N, mps", field=where)


def _config_file(v: str, where: str) -> None:
    if not Path(v).expanduser().is_file():
        raise DataError(f"config file {v!r} not found", field=where, kind="missing")


# ranges of the training recipe's options (stereopatch.training.train.TrainConfig and the run's own); the
# options that change the policy are checked by building its config (_check_policy_options)
_TRAIN_RANGES: dict[str, Any] = {
    "steps": lambda v, w: check_int(v, w, min=1),
    "batch_size": lambda v, w: check_int(v, w, min=1),
    "lr": lambda v, w: check_number(v, w, positive=True),
    "val_fraction": lambda v, w: check_number(v, w, min=0.0, below=1.0),
    "ckpt_every": lambda v, w: check_int(v, w, min=1),
    "val_every": lambda v, w: check_int(v, w, min=1),
    "log_every": lambda v, w: check_int(v, w, min=1),
    "state_noise": lambda v, w: check_number(v, w, min=0.0),
    "state_dropout": lambda v, w: check_number(v, w, min=0.0, below=1.0),
    "threads": lambda v, w: check_int(v, w, min=1),
    "device": _device,
    "config": _config_file,
}


def _check_train(train: dict[str, Any], preset: str, variants: list[str], heads: list[str]) -> set[int]:
    """Every ``[train]`` key: known, of its option's type, in its range; then the policy config the
    options resolve into, for every variant and head of the grid (their chunk lengths returned)."""
    from stereopatch.training.cli import train_cli

    _unknown("[train]", train, train_options())
    hints = typing.get_type_hints(train_cli)
    for k, v in train.items():
        where = f"[train].{k}"
        try:
            _typed(hints.get(k, Any), v, where)
            rule = _TRAIN_RANGES.get(k)
            if rule is not None:
                rule(v, where)
        except DataError as e:
            raise SpecError(str(e)) from None
    return _check_policy_options(train, preset, variants, heads)


def _check_policy_options(train: dict[str, Any], preset: str, variants: list[str], heads: list[str]) -> set[int]:
    from stereopatch.core.config import PolicyConfig, from_dict, get_preset, with_head
    from stereopatch.training.cli import resolve_cli_config

    names = set(inspect.signature(resolve_cli_config).parameters) - {"cfg", "variant", "name"}
    over = {k: (tuple(v) if isinstance(v, list) else v) for k, v in train.items() if k in names}
    chunks: set[int] = set()
    for head in heads:
        if "config" in train:
            try:
                raw = json.loads(Path(train["config"]).expanduser().read_text())
                base = from_dict(PolicyConfig, raw.get("policy", None) or raw)
                base = with_head(base, head, n_obs_steps=base.n_obs_steps if base.head == "dp" else 1)
            except (OSError, ValueError, AttributeError, TypeError) as e:
                raise SpecError(f"[train].config: {train['config']!r} is no policy config: "
                                f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        else:
            base = get_preset(preset, head=head)
        for variant in variants:
            try:
                chunks.add(int(resolve_cli_config(base, variant=variant, **over).chunk))
                continue
            except (ValueError, TypeError) as e:
                together = e
            for k, v in over.items():  # name the key when one alone is out of range
                try:
                    resolve_cli_config(base, variant=variant, **{k: v})
                except (ValueError, TypeError) as e:
                    raise SpecError(f"[train].{k}: {v!r} does not fit the {variant}-{head} policy: "
                                    f"{_one_line(e)}") from None
            raise SpecError(f"[train]: {', '.join(sorted(over))} do not fit together for {variant}-{head}: "
                            f"{_one_line(together)}")
    return chunks


def _one_line(e: BaseException) -> str:
    s = str(e)
    return s.splitlines()[0] if s else type(e).__name__


def _coverage(task: str, i: int, c: Any) -> Coverage:
    where = f"coverage[{i}]"
    if not isinstance(c, dict):
        raise SpecError(f"{where}: expected a table, got {c!r}")
    if task in ANCHOR_TASKS:
        _unknown(where, c, {"anchors", "demos_per_anchor"})
        if "anchors" not in c or "demos_per_anchor" not in c:
            raise SpecError(f"{where}: {task} coverage needs 'anchors' (a count 1..{N_ANCHORS} or a list of "
                            f"anchor indices) and 'demos_per_anchor'")
        a = c["anchors"]
        if isinstance(a, list):
            if not a or any(isinstance(x, bool) or not isinstance(x, int) or not 0 <= x < N_ANCHORS for x in a) \
                    or len(set(a)) != len(a):
                raise SpecError(f"{where}: anchors must be distinct indices in 0..{N_ANCHORS - 1}, got {a!r}")
            anchors = tuple(sorted(a))
        else:
            n = _int(f"{where}.anchors", a, 1)
            if n > N_ANCHORS:
                raise SpecError(f"{where}: anchors must be 1..{N_ANCHORS} (the {task} grid), got {n}")
            anchors = tuple(sorted(ANCHOR_ORDER[:n]))
        k = _int(f"{where}.demos_per_anchor", c["demos_per_anchor"], 1)
        return Coverage(anchors=anchors, demos_per_anchor=k, demos=k * len(anchors))
    if "demos" not in c or "anchors" in c or "demos_per_anchor" in c:
        raise SpecError(f"{where}: {task} has no anchor grid; give 'demos' (the number of demonstrations)")
    return Coverage(demos=_int(f"{where}.demos", c["demos"], 1))


def parse_spec(raw: dict[str, Any], source: str = "spec") -> Study:
    """Validate a parsed TOML document and expand it into cells (``SpecError`` on any problem; its
    message starts with ``source``, the spec file)."""
    try:
        return _parse_spec(raw, source)
    except SpecError as e:
        msg = str(e)
        raise SpecError(msg if msg.startswith(f"{source}:") else f"{source}: {msg}") from None


def _parse_spec(raw: dict[str, Any], source: str) -> Study:
    from ..envs.tasks import TASKS

    if not isinstance(raw, dict):
        raise SpecError(f"expected a TOML document, got {type(raw).__name__}")

    _unknown(source, raw, _TOP)
    st = raw.get("study")
    if not isinstance(st, dict):
        raise SpecError(f"{source}: missing the [study] table")
    _unknown("[study]", st, _STUDY)
    task = st.get("task")
    if task is None:
        raise SpecError(f"[study]: missing 'task' (one of {', '.join(sorted(TASKS))})")
    if not isinstance(task, str) or task not in TASKS:
        raise SpecError(f"[study]: unknown task {task!r}; known tasks: {', '.join(sorted(TASKS))}")
    preset = st.get("preset", "compact")
    if not isinstance(preset, str) or preset not in PRESETS:
        raise SpecError(f"[study]: unknown preset {preset!r}; known presets: {', '.join(sorted(PRESETS))}")
    variants = _list("[study].variants", st.get("variants", ["stereopatch"]))
    served = _served_variants(raw, variants)
    for v in variants:
        if v not in PERCEPTION_VARIANTS and not (isinstance(v, str) and v in served):
            raise SpecError(f"[study]: unknown variant {v!r}; known variants: {', '.join(PERCEPTION_VARIANTS)} "
                            f"(or a served policy: [variant.{v}] policy = \"ws://HOST:PORT\")")
    heads = _list("[study].heads", st.get("heads", ["act"]))
    for h in heads:
        if h not in HEADS:
            raise SpecError(f"[study]: unknown head {h!r}; known heads: {', '.join(HEADS)}")
    seeds = [_seed("[study].seeds", s) for s in _list("[study].seeds", st.get("seeds", [0]))]
    if "name" in st and (not isinstance(st["name"], str) or not st["name"].strip()):
        raise SpecError(f"[study].name: expected a non-empty string, got {st['name']!r}")
    cov_raw = raw.get("coverage")
    if cov_raw is None:
        raise SpecError(f"{source}: missing [[coverage]] (at least one coverage level)")
    coverages = [_coverage(task, i, c) for i, c in enumerate(_list("coverage", cov_raw))]

    env = _env_table(raw, task)

    # collection may skip failed expert episodes: reserve 100 seeds per demonstration
    n_demo_seeds = 100 * max(c.demos for c in coverages)
    collect = dict(_table(raw, "collect"))
    _unknown("[collect]", collect, _COLLECT)
    collect.setdefault("seed", 0)
    collect.setdefault("noise", 1.0)
    collect.setdefault("depth", "rendered")
    _seed("[collect].seed", collect["seed"], n_demo_seeds)
    _checked(check_number, collect["noise"], "[collect].noise", min=0.0)
    _check_depth(collect["depth"])

    train = dict(_table(raw, "train"))
    train.setdefault("steps", 2000)
    chunks = _check_train(train, preset, [v for v in variants if v in PERCEPTION_VARIANTS], heads)

    ev = dict(_table(raw, "eval"))
    _unknown("[eval]", ev, _EVAL)
    ev.setdefault("seed", 100_000)
    ev.setdefault("chunk", 10)
    _int("[eval].chunk", ev["chunk"], 1)
    if "n_action_steps" in ev:  # chunk reuse (``stereopatch eval --n-action-steps``); absent: cell keys as before
        _int("[eval].n_action_steps", ev["n_action_steps"], 1, min(chunks) if chunks else None)
    if task in ANCHOR_TASKS:
        if "episodes" in ev:
            raise SpecError(f"[eval]: {task} is evaluated per split; give 'seen' and 'heldout', not 'episodes'")
        ev["seen"] = _int("[eval].seen", ev.get("seen", 40), 1)
        ev["heldout"] = _int("[eval].heldout", ev.get("heldout", 40), 1)
        if ev["seen"] != ev["heldout"]:
            raise SpecError("[eval]: episodes alternate seen / held-out positions, so 'seen' must equal 'heldout'")
    else:
        if "seen" in ev or "heldout" in ev:
            raise SpecError(f"[eval]: {task} has no seen/held-out split; give 'episodes'")
        ev["episodes"] = _int("[eval].episodes", ev.get("episodes", 50), 1)
    n_eval = ev.get("episodes", 0) or 2 * ev["seen"]
    _seed("[eval].seed", ev["seed"], n_eval)
    if ev["seed"] < collect["seed"] + n_demo_seeds and collect["seed"] < ev["seed"] + n_eval:
        raise SpecError(f"[eval]: seed {ev['seed']} overlaps the collection seeds from {collect['seed']}; "
                        "evaluate on seeds never used in training")

    res = dict(_table(raw, "resources"))
    _unknown("[resources]", res, _RES)
    res.setdefault("collect_cpus", 1)
    res.setdefault("train_cpus", 1)
    res.setdefault("eval_cpus", 1)
    res.setdefault("train_gpus", "auto")
    if not any(res["train_gpus"] == c and type(res["train_gpus"]) is type(c) for c in ("auto", 0, 1)):
        raise SpecError(f"[resources]: train_gpus must be 'auto', 0 or 1, got {res['train_gpus']!r}")
    _int("[resources].train_cpus", res["train_cpus"], 1)  # also the training's torch threads
    for k in ("collect_cpus", "eval_cpus"):  # Ray takes fractions of a CPU
        _checked(check_number, res[k], f"[resources].{k}", positive=True)
    retries = _table(raw, "retries")
    _unknown("[retries]", retries, {"max"})
    n_retries = _int("[retries].max", retries.get("max", 2), 0, 100)

    cells = tuple(Cell(task=task, preset=preset, variant=v, head=h, seed=s, coverage=c, collect=collect,
                       train=train, eval=ev, resources=res, policy=served.get(v), env=env)
                  for c in coverages for h in heads for s in seeds for v in variants)
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        raise SpecError(f"{source}: two cells resolve to the same configuration (duplicate coverage, variant or seed)")
    return Study(name=str(st.get("name", Path(source).stem)), cells=cells, retries=n_retries, raw=raw,
                 source=source)


def _env_table(raw: dict[str, Any], task: str) -> dict[str, Any]:
    """``[env]``: options of the task's environment, for collection and evaluation alike."""
    env = dict(_table(raw, "env"))
    if env and not task.startswith("robosuite/"):
        raise SpecError(f"[env]: {task} takes no environment options (robosuite tasks take "
                        f"{', '.join(sorted(_ENV_ROBOSUITE))})")
    _unknown("[env]", env, set(_ENV_ROBOSUITE))
    for k, hi in _ENV_ROBOSUITE.items():
        if k in env:
            _int(f"[env].{k}", env[k], 0, hi)
    return env


def _served_variants(raw: dict[str, Any], variants: list[Any]) -> dict[str, str]:
    """``[variant.NAME] policy = "ws://HOST:PORT"``: variant name -> its policy server (checked for
    form and the loopback / allow-list rule, never connected to here)."""
    from stereopatch.remote.client import parse_url

    table = _table(raw, "variant")
    out = {}
    for name, t in table.items():
        where = f"[variant.{name}]"
        if not isinstance(t, dict):
            raise SpecError(f"{where}: expected a table, got {t!r}")
        _unknown(where, t, {"policy"})
        pol = t.get("policy")
        if not isinstance(pol, str) or not pol.startswith(("ws://", "wss://")):
            raise SpecError(f"{where}.policy: expected a policy server \"ws://HOST:PORT\", got {pol!r}")
        if name in PERCEPTION_VARIANTS:
            raise SpecError(f"{where}: {name!r} is a perception variant the study trains; name the served policy otherwise")
        if name not in [v for v in variants if isinstance(v, str)]:
            raise SpecError(f"{where}: {name!r} is not in [study].variants")
        try:
            parse_url(pol)
        except ValueError as e:
            raise SpecError(f"{where}.policy: {e}") from None
        out[name] = pol
    return out


def _table(raw: dict[str, Any], name: str) -> dict[str, Any]:
    t = raw.get(name, {})
    if not isinstance(t, dict):
        raise SpecError(f"[{name}]: expected a table, got {t!r}")
    return t


def _check_depth(v: Any) -> None:
    from stereopatch.data.depth import DEPTH_SOURCES

    if not isinstance(v, str) or not (v in DEPTH_SOURCES and v != "onnx" or v.startswith("onnx:") and len(v) > 5):
        raise SpecError(f"[collect].depth: expected one of rendered, sgbm, onnx:PATH, got {v!r}")


def check_resources(study: Study, cpus: float | None, gpus: float | None = None, where: str = "this machine") -> None:
    """Refuse a study whose stages ask for more than ``where`` provides (``cpus`` CPUs, ``gpus``
    GPUs; None = unknown, not checked): Ray would wait for them forever. One line naming the spec
    file, the key, what is asked and what there is."""
    for c in study.cells:
        r = c.resources
        for k in ("collect_cpus", "train_cpus", "eval_cpus"):
            if cpus is not None and float(r[k]) > float(cpus) + 1e-9:
                raise SpecError(f"{study.source}: [resources].{k} = {r[k]} but {where} has {_count(cpus)} CPU(s); "
                                "a task asking for more would wait forever: lower it or add CPUs")
        if r["train_gpus"] == 1 and gpus is not None and float(gpus) < 1:
            raise SpecError(f"{study.source}: [resources].train_gpus = 1 but {where} has no GPU; "
                            "use 'auto' (a GPU where there is one) or 0")


def _count(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def load_spec(path: str | Path) -> Study:
    """Read and validate a study TOML file."""
    p = Path(path)
    if not p.is_file():
        raise SpecError(f"study spec {str(p)!r} not found")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{p}: not valid TOML: {e}") from None
    return parse_spec(raw, str(p))
