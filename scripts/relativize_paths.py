"""Rewrite the machine paths in bundled result files as paths relative to the file that names them.

Files written before paths were relative (``eval.json``, ``run.json``, a study cell's ``state.json``,
``*.results.jsonl``, ``log.txt``) name the folders of the machine that wrote them
(``/work/rq2run/train/<key>``). This rewrites them in place, the way the current writers write:

- where the old machine's folder is known, a path under it becomes a path relative to the file
  (``../../train/<key>``). Old folders are found from files that name themselves: a policy's
  ``eval.json`` names its own folder (``policy``), a study cell's ``eval.json`` its results file
  beside it (``results_file``); ``--map OLD=NEW`` adds one by hand (NEW relative to the current folder);
- a source file or installed package in a traceback becomes ``<src>/...`` / ``<site-packages>/...``.

Every other absolute path left over is listed and the exit status is 1. JSON is rewritten with its
own indentation (numbers round-trip exactly). Usage::

    .venv/bin/python scripts/relativize_paths.py sample_data --map /work/main=. --map /work/wt/studies=.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable

NAMES = ("eval.json", "run.json", "state.json", "log.txt")
ABS = re.compile(r"""(?<![\w.<>~])(/(?:root|home|tmp|work|Users|mnt|opt|srv|var|data)/[^\s"'\\,)\]]*)""")
SITE = re.compile(r"""/[^\s"'\\]*?/(?:lib/python3\.\d+/)?site-packages/""")
SRC = re.compile(r"""/[^\s"'\\]*?/(?=(?:stereopatch|workbench)/[^\s"'\\]*\.py)""")


def result_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and (p.name in NAMES or p.name.endswith(".results.jsonl")))


def common_root(old: str, new: Path) -> tuple[str, Path] | None:
    """Strip the trailing components ``old`` and ``new`` share: (old root, new root)."""
    o, n = list(Path(old).parts), list(new.resolve().parts)
    k = 0
    while k < min(len(o), len(n)) - 1 and o[-1 - k] == n[-1 - k]:
        k += 1
    if k == 0:
        return None
    return str(Path(*o[:len(o) - k])), Path(*n[:len(n) - k])


def anchors(files: list[Path]) -> dict[str, Path]:
    """Old machine folders -> where they are here, from files that name themselves."""
    roots: dict[str, Path] = {}
    for f in files:
        if f.name != "eval.json":
            continue
        s = json.loads(f.read_text())
        pairs = []
        if (f.parent / "config.json").is_file() and isinstance(s.get("policy"), str):
            pairs.append((s["policy"], f.parent))  # a policy folder's own evaluation
        rf = s.get("results_file")
        if isinstance(rf, str) and (f.parent / Path(rf).name).is_file():
            pairs.append((rf, f.parent / Path(rf).name))  # the results file beside it
        for old, new in pairs:
            if Path(old).is_absolute():
                r = common_root(old, new)
                if r:
                    roots.setdefault(r[0], r[1])
    return roots


def rewriter(file: Path, roots: dict[str, Path]) -> Callable[[str], str]:
    order = sorted(roots.items(), key=lambda kv: -len(kv[0]))

    def one(s: str) -> str:
        for old, new in order:
            if s == old or s.startswith(old + "/"):
                if re.fullmatch(r"[^\s'\"]+", s):  # the whole string is a path: relative to the file
                    target = new / s[len(old):].lstrip("/")
                    return Path(os.path.relpath(target.resolve(), file.resolve().parent)).as_posix()
        s = SRC.sub("<src>/", SITE.sub("<site-packages>/", s))  # source and packages in tracebacks
        for old, new in order:  # paths inside text (a log line)
            rel = Path(os.path.relpath(new.resolve(), file.resolve().parent)).as_posix()
            s = re.sub(re.escape(old) + r"(?=[/\s'\")\],:]|$)", lambda _m, r=rel: r, s)
        return s

    return one


def walk(obj: Any, fn: Callable[[str], str]) -> Any:
    if isinstance(obj, str):
        return fn(obj)
    if isinstance(obj, list):
        return [walk(v, fn) for v in obj]
    if isinstance(obj, dict):
        return {k: walk(v, fn) for k, v in obj.items()}
    return obj


def beside(obj: Any, file: Path) -> Any:
    """``results_file`` / ``log`` values relative to the folder a run started in, naming a file beside
    ``file``: that file's name."""
    if isinstance(obj, list):
        return [beside(v, file) for v in obj]
    if not isinstance(obj, dict):
        return obj
    out = {}
    for k, v in obj.items():
        if k in ("results_file", "log") and isinstance(v, str) and v and not Path(v).is_absolute() \
                and not (file.parent / v).is_file() and (file.parent / Path(v).name).is_file():
            v = Path(v).name
        out[k] = beside(v, file)
    return out


def indent_of(text: str) -> int | None:
    lines = text.splitlines()
    if len(lines) < 2:
        return None
    return len(lines[1]) - len(lines[1].lstrip(" "))


def rewrite(file: Path, roots: dict[str, Path]) -> str:
    fn = rewriter(file, roots)
    text = file.read_text()
    if file.name.endswith(".jsonl"):
        lines = [json.dumps(walk(json.loads(x), fn), allow_nan=False) if x.strip() else x for x in text.split("\n")]
        return "\n".join(lines)
    if file.suffix == ".json":
        obj = beside(walk(json.loads(text), fn), file)
        out = json.dumps(obj, indent=indent_of(text))
        return out + ("\n" if text.endswith("\n") else "")
    return fn(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--map", action="append", default=[], metavar="OLD=NEW",
                    help="an old machine folder and where it is here")
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a file would change")
    a = ap.parse_args(argv)
    files = [f for d in a.folders for f in result_files(d)]
    roots = anchors(files)
    for m in a.map:
        old, _, new = m.partition("=")
        roots[old.rstrip("/")] = Path(new)
    for old, new in sorted(roots.items()):
        print(f"{old} -> {new}")
    changed, left = 0, []
    for f in files:
        new_text = rewrite(f, roots)
        if new_text != f.read_text():
            changed += 1
            if not a.check:
                f.write_text(new_text)
        for no, line in enumerate(new_text.splitlines(), 1):
            for m in ABS.finditer(line):
                left.append(f"{f}:{no}: {m.group(1)}")
    print(f"{changed} of {len(files)} file(s) {'would change' if a.check else 'rewritten'}")
    for x in left:
        print(f"absolute path left: {x}", file=sys.stderr)
    return 1 if left or (a.check and changed) else 0


if __name__ == "__main__":
    sys.exit(main())
