"""No bundled file names a folder of the machine that wrote it.

Result files name policies, results and data relative to themselves (docs/evaluation.md, "Paths in
files"), and logs write source files and packages as ``<src>/`` and ``<site-packages>/``; the docs
use repository-relative paths. A file of ``sample_data/`` or ``docs/`` with an absolute machine path
(``/root/``, ``/home/``, ``/tmp/``, ``/work/``, ``/Users/``, ``C:\\``, ...) fails, naming file and line.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCANNED = ("sample_data", "docs")
TEXT = {".json", ".jsonl", ".md", ".txt", ".toml", ".svg", ".csv", ".yaml", ".yml"}
# a path under a folder that only exists on some machine (not inside a URL, a word or a relative
# path; the bare folder names, as this docstring writes them, are no path)
MACHINE_PATH = re.compile(r"(?<![\w.:/~<>$-])/(?:root|home|tmp|work|Users|mnt|private/var|var/folders)/[^\s\"'`),\]]+"
                          r"|(?<![\w])[A-Za-z]:\\{1,2}[^\s\"'`\\]+")


def machine_paths(text: str) -> list[tuple[int, str]]:
    """(line number, path) of each machine path in ``text``."""
    return [(no, m.group(0)) for no, line in enumerate(text.splitlines(), 1) for m in MACHINE_PATH.finditer(line)]


def test_the_detector_finds_machine_paths_and_only_them():
    found = machine_paths('{"policy": "/work/rq2run/train/abc"}\n'
                          '  File "/home/me/.venv/lib/python3.11/site-packages/ray/worker.py", line 3\n'
                          '{"log": "C:\\\\Users\\\\me\\\\log.txt"}\n'
                          "see /tmp/x.json and (/root/data)\n")
    assert [no for no, _ in found] == [1, 2, 3, 4, 4]
    assert found[0][1] == "/work/rq2run/train/abc" and found[4][1] == "/root/data"
    clean = ('{"policy": "../../train/abc", "results_file": "eval.results.jsonl"}\n'
             '  File "<src>/stereopatch/study/cells.py", File "<site-packages>/ray/worker.py"\n'
             "https://example.org/home/page ~/data/x sample_data/policies/stereopatch_act /api/studies/rq2 "
             "`stereopatch eval --results runs/pp.results.jsonl` a:b ratio 3:1 (`/root/`, `/tmp/`, `C:\\`)\n")
    assert machine_paths(clean) == []


def _files() -> list[Path]:
    return sorted(p for d in SCANNED for p in (ROOT / d).rglob("*") if p.is_file() and p.suffix.lower() in TEXT)


def test_the_scan_reads_the_bundled_result_files():
    names = {p.name for p in _files()}
    assert {"eval.json", "run.json", "state.json", "eval.results.jsonl", "log.txt", "evaluation.md"} <= names


@pytest.mark.parametrize("folder", SCANNED)
def test_no_bundled_file_names_a_machine_folder(folder):
    bad = []
    for p in _files():
        if p.relative_to(ROOT).parts[0] != folder:
            continue
        text = p.read_text(encoding="utf-8", errors="replace")
        bad += [f"{p.relative_to(ROOT)}:{no}: {path}" for no, path in machine_paths(text)]
    assert not bad, ("absolute machine paths (write them relative to the file; bundled results: "
                     "scripts/relativize_paths.py):\n" + "\n".join(bad[:40])
                     + (f"\n... and {len(bad) - 40} more" if len(bad) > 40 else ""))
