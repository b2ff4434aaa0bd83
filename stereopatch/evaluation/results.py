"""The results file of an evaluation campaign: JSON lines, one finished episode at a time.

A campaign never holds its results only in memory. Its results file starts with one header line
that says which campaign it belongs to, then gets one line per finished episode, in the order the
episodes finish (not necessarily index order when several workers run)::

    {"type": "campaign", "format": "stereopatch-eval-results", "version": 1,
     "campaign": {"policy": ..., "policy_id": ..., "task": ..., "seed": ..., "episodes": ...,
                  "env": {...}, "schedule": ..., "milestone_order": [...],
                  "n_action_steps": N (only for a campaign that reuses chunks: ``--n-action-steps``)},
     "info": {"created": ..., "stereopatch": ...}}
    {"type": "episode", "index": 0, "seed": 1000, "success": true, "milestones": {...}, ...}

Each line is written whole, flushed and fsynced before the campaign goes on, so a killed campaign
(even ``kill -9``) keeps every episode that finished; a line torn by a crash in the middle of a
write (power loss) is ignored on reading and cut off when the campaign resumes. ``ResultsWriter``
creates or resumes a file (refusing one that belongs to another campaign, or one another process is
writing: it holds an exclusive ``flock``), ``read_results`` reads one back. Reading also accepts a
summary JSON written before results files existed (an ``eval.json`` with a ``results`` list), and
maps older split names (``held_out``) to the current ones.

Paths in files are relative to the file that names them (``relative_path``), so a folder of results
moves between machines and checkouts whole: the header's ``policy`` and ``record`` are written
relative to the results file and read back resolved against it (``resolve_path``; absolute paths of
older files are read as they are). Free text that may hold this machine's paths (logs, tracebacks)
goes through ``scrub_paths`` before it is stored. In memory (``Results.campaign``, summaries) paths
are absolute.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import functools
import json
import os
import re
import sys
import sysconfig
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from stereopatch.core.jsonsafe import dumps

FORMAT = "stereopatch-eval-results"
VERSION = 1
# what must agree for a results file to continue a campaign (``policy`` itself may move: its id counts)
IDENTITY_KEYS = ("policy_id", "task", "seed", "episodes", "env", "schedule", "n_action_steps", "encoder_precision")


# ----------------------------------------------------------------------------------------------
# paths in files


def relative_path(target: str | os.PathLike, file: str | os.PathLike) -> str:
    """``target`` as ``file`` should name it: relative to the folder that holds ``file``, with ``/``
    separators (absolute only where no relative path exists: another drive on Windows)."""
    t, base = Path(target).resolve(), Path(file).resolve().parent
    try:
        return Path(os.path.relpath(t, base)).as_posix()
    except ValueError:
        return t.as_posix()


def resolve_path(value: str | os.PathLike, file: str | os.PathLike) -> str:
    """A path read from ``file``: relative ones against the folder that holds ``file``; absolute ones
    (files written before paths were relative) as they are."""
    p = Path(value)
    if p.is_absolute():
        return str(p)
    return str((Path(file).resolve().parent / p).resolve())


@functools.lru_cache(maxsize=1)
def _machine_prefixes() -> tuple[tuple[str, str], ...]:
    """(prefix, placeholder): where this Python, its packages, this source tree and home live."""
    paths = sysconfig.get_paths()
    src = Path(__file__).resolve().parents[2]  # the folder that holds the stereopatch package
    out = [(paths.get("purelib", ""), "<site-packages>"), (paths.get("platlib", ""), "<site-packages>"),
           (str(src), "<src>"), (sys.prefix, "<python>"), (sys.base_prefix, "<python>"), (str(Path.home()), "~")]
    return tuple((p.rstrip("/\\"), label) for p, label in out if len(p.rstrip("/\\")) > 1)


def scrub_paths(text: str, bases: dict[str | os.PathLike, str] | None = None) -> str:
    """``text`` without this machine's absolute paths: each folder in ``bases`` (folder -> what to
    write instead, e.g. its path relative to the file the text goes into), then this Python's
    packages (``<site-packages>``), its prefix (``<python>``), the source tree (``<src>``) and the
    home folder (``~``), longest first, each only as whole path components. Idempotent."""
    pairs = [(form.rstrip("/\\"), str(v)) for p, v in (bases or {}).items()
             for form in {str(Path(p).resolve()), os.path.abspath(p)}]
    for prefix, label in sorted(pairs + list(_machine_prefixes()), key=lambda x: -len(x[0])):
        # followed by a separator, a quote, a space, a bracket, a comma or colon, or the end
        text = re.sub(re.escape(prefix) + r"(?=[/\\\s'\")\],:]|$)", lambda _m, lab=label: lab, text)
    return text


CAMPAIGN_PATHS = ("policy", "record")  # the header's paths (``policy`` may also be ``expert`` or a ws:// server)


def _map_campaign_paths(campaign: dict[str, Any], fn: Any) -> dict[str, Any]:
    out = dict(campaign)
    for k in CAMPAIGN_PATHS:
        v = out.get(k)
        if isinstance(v, str) and v and not (k == "policy" and (v == "expert" or v.startswith(("ws://", "wss://")))):
            out[k] = fn(v)
    return out


def campaign_for_file(campaign: dict[str, Any], file: str | os.PathLike) -> dict[str, Any]:
    """A campaign header as ``file`` stores it: its paths relative to ``file``."""
    return _map_campaign_paths(campaign, lambda v: relative_path(v, file))


def campaign_from_file(campaign: dict[str, Any], file: str | os.PathLike) -> dict[str, Any]:
    """A campaign header read from ``file``: its paths absolute again (``resolve_path``)."""
    return _map_campaign_paths(campaign, lambda v: resolve_path(v, file))


class ResultsFileError(ValueError):
    """A results file is unreadable, belongs to another campaign, or is in use."""


@dataclass
class EpisodeResult:
    """One finished campaign episode. ``milestones`` are as the env reported them (each reached at
    some step); ``split`` is ``seen`` / ``heldout`` (pick_place) and ``kind`` the position kind
    (``seen`` / ``between`` / ``beyond``); ``finished`` the wall-clock time it finished (Unix s)."""

    index: int
    seed: int
    success: bool
    milestones: dict[str, bool]
    failure: str | None
    steps: int
    split: str | None = None
    wall_s: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)
    kind: str | None = None
    finished: float | None = None

    def to_line(self) -> str:
        return dumps({"type": "episode", **asdict(self)}, what="episode result")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeResult:
        """From a results line or an older summary's ``results`` entry (older split names read)."""
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        missing = [k for k in ("index", "seed", "success", "milestones", "failure", "steps") if k not in kw]
        if missing:
            raise ResultsFileError(f"episode record lacks {', '.join(missing)}: {sorted(d)}")
        kind = kw.get("kind") or (kw.get("extras") or {}).get("position_kind")
        kw["kind"] = _canonical(kind)
        kw["split"] = _split_of(kw.get("split"))
        return cls(**kw)


def _canonical(name: str | None) -> str | None:
    if name is None:
        return None
    from stereopatch.envs.tasks import SPLIT_ALIASES

    return SPLIT_ALIASES.get(name, name)


def _split_of(name: str | None) -> str | None:
    from stereopatch.envs.tasks import split_of

    return split_of(name)


@dataclass
class Results:
    """A results file read back: its header, its episodes (first record per index, index order)."""

    path: Path
    header: dict[str, Any]
    episodes: list[EpisodeResult]
    torn: bool = False  # the last line was cut off (ignored)
    duplicates: int = 0  # records of an index already seen (ignored)
    legacy: bool = False  # read from a summary JSON, not a results file

    @property
    def campaign(self) -> dict[str, Any]:
        return self.header.get("campaign", {})

    @property
    def expected(self) -> int:
        return int(self.campaign.get("episodes") or len(self.episodes))

    @property
    def missing(self) -> list[int]:
        done = {r.index for r in self.episodes}
        return [i for i in range(self.expected) if i not in done]


def read_results(path: str | os.PathLike) -> Results:
    """Read a results file (or an older summary JSON with a ``results`` list)."""
    path = Path(path)
    if not path.is_file():
        raise ResultsFileError(f"results file {path} does not exist")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ResultsFileError(f"results file {path} is not UTF-8 text: {e}") from None
    try:  # one JSON document (not JSON lines): an older summary with its per-episode results
        whole = json.loads(text)
    except json.JSONDecodeError:
        whole = None
    if isinstance(whole, dict) and isinstance(whole.get("results"), list):
        return _from_summary(path, whole)
    lines = text.split("\n")
    torn = False
    if lines and lines[-1] == "":
        lines.pop()
    elif lines:  # no final newline: the last line is complete only if it parses
        try:
            json.loads(lines[-1])
        except json.JSONDecodeError:
            lines.pop()
            torn = True
    if not lines:
        raise ResultsFileError(f"results file {path} is empty (no campaign header)")
    records = []
    for no, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise ResultsFileError(f"{path}:{no}: not a JSON line ({e.msg}); the file is damaged") from None
        if not isinstance(rec, dict):
            raise ResultsFileError(f"{path}:{no}: expected a JSON object, got {type(rec).__name__}")
        records.append((no, rec))
    no, header = records[0]
    if header.get("type") != "campaign" or header.get("format") != FORMAT:
        raise ResultsFileError(f"{path} is not an evaluation results file (its first line is no "
                               f"{FORMAT!r} campaign header)")
    if int(header.get("version", 0)) > VERSION:
        raise ResultsFileError(f"{path}: results format version {header.get('version')} is newer than this "
                               f"stereopatch reads ({VERSION}); upgrade stereopatch")
    by_index: dict[int, EpisodeResult] = {}
    dup = 0
    for no, rec in records[1:]:
        if rec.get("type") != "episode":
            continue
        try:
            r = EpisodeResult.from_dict(rec)
        except (ResultsFileError, TypeError) as e:
            raise ResultsFileError(f"{path}:{no}: {e}") from None
        if r.index in by_index:
            dup += 1
            continue
        by_index[r.index] = r
    if isinstance(header.get("campaign"), dict):
        header = {**header, "campaign": campaign_from_file(header["campaign"], path)}
    return Results(path, header, [by_index[i] for i in sorted(by_index)], torn=torn, duplicates=dup)


def _from_summary(path: Path, s: dict[str, Any]) -> Results:
    eps = [EpisodeResult.from_dict(r) for r in s["results"]]
    for i, r in enumerate(eps):
        if r.index < 0:
            r.index = i
    campaign = campaign_from_file({k: s.get(k) for k in ("policy", "task", "seed")}, path)
    campaign["episodes"] = int(s.get("episodes") or len(eps))
    if s.get("milestone_order"):
        campaign["milestone_order"] = list(s["milestone_order"])
    if s.get("n_action_steps") is not None:  # a campaign that reused chunks (--n-action-steps)
        campaign["n_action_steps"] = int(s["n_action_steps"])
    header = {"type": "campaign", "format": FORMAT, "version": 0, "campaign": campaign}
    return Results(path, header, sorted(eps, key=lambda r: r.index), legacy=True)


def identity_mismatch(stored: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """How campaign ``stored`` (a file's header) differs from ``wanted`` in ``IDENTITY_KEYS``."""
    def norm(v: Any) -> Any:
        return json.loads(json.dumps(v, sort_keys=True))

    return [f"{k}: the file has {stored.get(k)!r}, this campaign {wanted.get(k)!r}"
            for k in IDENTITY_KEYS if norm(stored.get(k)) != norm(wanted.get(k))]


class ResultsWriter:
    """Appends finished episodes to a campaign's results file (created, or resumed with ``resume``).

    ``done`` holds the episodes the file already has. Opening a file that exists without
    ``resume``, one whose header describes another campaign, or one another writer holds raises
    ResultsFileError naming the problem."""

    def __init__(self, path: str | os.PathLike, campaign: dict[str, Any], *, resume: bool = False,
                 fsync: bool = True, info: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.fsync = bool(fsync)
        self.done: dict[int, EpisodeResult] = {}
        self.torn = False
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists and not resume:
            n = _count_episodes(self.path)
            raise ResultsFileError(f"results file {self.path} already exists ({n} episode(s) recorded); pass "
                                   "--resume to continue that campaign, or choose another --results path")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a+b")
        try:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._f.close()
            raise ResultsFileError(f"results file {self.path} is being written by another campaign right now") from None
        try:
            if os.fstat(self._f.fileno()).st_size == 0:
                header = {"type": "campaign", "format": FORMAT, "version": VERSION,
                          "campaign": campaign_for_file(campaign, self.path),
                          "info": {"created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                                   **(info or {})}}
                self._write(dumps(header, what="results header"))
                _fsync_dir(self.path.parent)
            else:
                self._resume(campaign)
        except BaseException:
            self.close()
            raise

    def _resume(self, campaign: dict[str, Any]) -> None:
        old = read_results(self.path)
        if old.legacy:
            raise ResultsFileError(f"{self.path} is a summary, not a results file: it cannot be resumed")
        diff = identity_mismatch(old.campaign, campaign)
        if diff:
            raise ResultsFileError(f"results file {self.path} belongs to another campaign, not resumed ("
                                   + "; ".join(diff) + "); use the same settings, or another --results path")
        self.done = {r.index: r for r in old.episodes}
        self.torn = old.torn
        self._f.seek(0)
        data = self._f.read()
        if not data.endswith(b"\n"):
            if old.torn:  # cut the torn line off; the episode it held is run again
                self._f.truncate(data.rfind(b"\n") + 1)
            else:
                self._f.write(b"\n")
            self._sync()

    def _write(self, line: str) -> None:
        self._f.write(line.encode("utf-8") + b"\n")
        self._sync()

    def _sync(self) -> None:
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def append(self, result: EpisodeResult) -> None:
        """Write one finished episode (whole line, flushed, fsynced)."""
        if result.index in self.done:
            raise ResultsFileError(f"episode {result.index} is already in {self.path}")
        self._write(result.to_line())
        self.done[result.index] = result

    def close(self) -> None:
        if not self._f.closed:
            try:
                fcntl.flock(self._f.fileno(), fcntl.LOCK_UN)
            finally:
                self._f.close()

    def __enter__(self) -> ResultsWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _count_episodes(path: Path) -> int | str:
    try:
        return len(read_results(path).episodes)
    except ResultsFileError:
        return "unreadable"


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
