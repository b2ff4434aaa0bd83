"""Studies in the workbench (engine; no web or viewer imports): registered study folders, their
reports, a cell's evaluation episodes, and opening one of them with the cell's policy.

A study folder is what ``stereopatch study run`` writes (see docs/studies.md). Its report is
recomputed when a cell finishes (keyed by the folder's finished-cell files). A damaged cell (a
``cell.json`` that lacks a field or whose keys are no plain folder names, a results line that is no
episode record) is listed under ``damaged`` with its reason and left out; the other cells are
served, and the damaged one's routes answer 422 with the reason. Every path a cell leads to
(its folder, its policy, its recordings) is checked to lie inside the study folder. Opening evaluation
episode ``i`` of a cell registers the cell's trained policy with the Session and the recorded
rollout of that episode: ``cells/<key>/episodes/eval_<seed>`` if it is there and its cameras are
placed, else the episode is run again now and recorded there (a recording whose camera pose is all
zeros, written before evaluations read the cameras after the reset, is recorded again). A re-run
is the same episode (reset seed ``seed + i``, the controller re-seeded, one torch thread), and its
outcome is checked against the recorded one. A cell whose policy is not in the folder (a study
shipped without ``train/``) cannot be opened: :meth:`StudyLibrary.open_refusal` says why (409).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from stereopatch.study import cells as C
from stereopatch.study.report import build_report, kind_of, read_episodes, split_of
from stereopatch.study.status import CellDamaged, StudyFolderError, scan_cells
from stereopatch.core.validation import DataError, check_inside

from .errors import Conflict, InvalidData, NotFound, PathNotAllowed, SessionError


def default_study_dirs() -> list[Path]:
    """Every study folder under the repository's ``sample_data/studies``: its folders, and the folders
    of a group that holds one study per task (``rq1/lift``, ``rq1/can``)."""
    root = Path(__file__).resolve().parent.parent / "sample_data" / "studies"
    if not root.is_dir():
        return []
    return sorted(p for pattern in ("*", "*/*") for p in root.glob(pattern) if (p / "study.json").is_file())


def _cameras_unplaced(rec: Path) -> bool:
    """True when a recorded episode's reference camera has an all-zero pose: recorded by an
    evaluation that read the cameras before the simulator's first reset placed them (its point
    cloud would collapse onto the origin), so Open records it again."""
    import json

    import numpy as np

    try:
        cam = (json.loads((rec / "manifest.json").read_text()).get("cameras") or {}).get("rgb")
        T = np.asarray(cam["T_world_from_cam"], np.float64) if cam else None
    except (OSError, ValueError, KeyError, TypeError):
        return False  # unreadable: registering it reports what is wrong
    return T is not None and T.shape == (4, 4) and not np.abs(T[:3]).any()


class StudyLibrary:
    """The studies a workbench serves, by name (the folder's name, made unique)."""

    def __init__(self, folders: list[str | Path] | None = None):
        self.folders: dict[str, Path] = {}
        self._reports: dict[str, tuple[tuple, dict[str, Any]]] = {}
        self._plots: dict[str, tuple[tuple, bytes]] = {}
        self.lock = threading.RLock()
        for f in folders or []:
            self.add(f)

    def add(self, folder: str | Path) -> str:
        p = Path(folder).expanduser().resolve()
        try:
            manifest, _, _ = scan_cells(p)
        except StudyFolderError as e:
            raise InvalidData(str(e)) from None
        with self.lock:
            for n, q in self.folders.items():
                if q == p:
                    return n
            name = str(manifest.get("name") or p.name)
            base, i = name, 2
            while name in self.folders:
                name, i = f"{base}-{i}", i + 1
            self.folders[name] = p
            return name

    def names(self) -> list[str]:
        return list(self.folders)

    def folder(self, name: str) -> Path:
        try:
            return self.folders[name]
        except KeyError:
            raise NotFound(f"no study {name!r}; known: {', '.join(self.folders) or 'none'}") from None

    def _stamp(self, name: str) -> tuple:
        root = self.folder(name)
        files = [root / "study.json"]
        for f in ("cell.json", "eval.json", "eval.results.jsonl"):  # a cell finished, changed or damaged
            files += sorted(root.glob(f"cells/*/{f}"))
        out = []
        for f in files:
            try:
                st = f.stat()
            except OSError:
                continue
            out.append((str(f), st.st_mtime_ns, st.st_size))
        return tuple(out)

    def report(self, name: str) -> dict[str, Any]:
        """The study's report (``stereopatch study report``'s JSON), cached until a cell finishes."""
        stamp = self._stamp(name)
        with self.lock:
            hit = self._reports.get(name)
            if hit and hit[0] == stamp:
                return hit[1]
        try:
            rep = build_report(self.folder(name))
        except StudyFolderError as e:  # study.json went away or was damaged since it was added
            raise InvalidData(f"study {name!r}: {e}") from None
        with self.lock:
            self._reports[name] = (stamp, rep)
        return rep

    def summary(self, name: str) -> dict[str, Any]:
        """Name, task, cell counts and the damaged cells (``{"key", "name", "reason"}``). A study
        whose folder became unreadable is listed with ``error`` rather than failing the list."""
        try:
            rep = self.report(name)
        except (SessionError, StudyFolderError) as e:
            return {"name": name, "task": "", "cells": 0, "finished": 0, "folder": str(self.folder(name)),
                    "damaged": [], "error": str(e)}
        damaged = rep.get("damaged", [])
        return {"name": name, "task": rep["task"] or "",
                "cells": len(rep["cells"]) + len(rep["unfinished"]) + len(damaged),
                "finished": len(rep["cells"]), "folder": str(self.folder(name)), "damaged": damaged}

    def plot_png(self, name: str) -> bytes:
        """The report's plots as PNG bytes (needs matplotlib), cached like the report."""
        import tempfile

        stamp = self._stamp(name)
        with self.lock:
            hit = self._plots.get(name)
            if hit and hit[0] == stamp:
                return hit[1]
        rep = self.report(name)
        if not rep["cells"]:
            raise NotFound(f"study {name!r} has no finished cell to plot yet")
        try:
            from stereopatch.study.plots import save_plots
        except ImportError as e:  # pragma: no cover - without the studies extra
            raise SessionError(f"plots need matplotlib: {e}") from None
        with tempfile.TemporaryDirectory() as tmp:
            png = save_plots(rep, Path(tmp) / "plot.png").read_bytes()
        with self.lock:
            self._plots[name] = (stamp, png)
        return png

    def cell(self, name: str, key: str) -> dict[str, Any]:
        """The configuration of cell ``key``; InvalidData (422) with the reason for a damaged one."""
        root = self.folder(name)
        try:
            _, cells, damaged = scan_cells(root)
        except StudyFolderError as e:
            raise InvalidData(f"study {name!r}: {e}") from None
        for c in cells:
            if c["key"] == key:
                return c
        for d in damaged:
            if d["key"] == key:
                raise InvalidData(f"cell {key} of study {name!r} is damaged: {d['reason']}")
        raise NotFound(f"study {name!r} has no cell {key!r}")

    def _inside(self, name: str, path: Path, what: str) -> Path:
        """``path`` (symlinks followed) if it lies inside the study folder, else PathNotAllowed."""
        try:
            return check_inside(path, self.folder(name), what)
        except DataError as e:
            raise PathNotAllowed(f"study {name!r}: {e}") from None

    def _read_episodes(self, name: str, cell: dict[str, Any], cdir: Path) -> list[dict[str, Any]]:
        try:
            return read_episodes(cdir)
        except CellDamaged as e:
            raise InvalidData(f"cell {cell['key']} of study {name!r} is damaged: {e}") from None

    def _policy_dir(self, name: str, cell: dict[str, Any]) -> Path | None:
        if "train_key" not in cell:
            return None
        return self._inside(name, C.train_dir(self.folder(name), cell), f"the policy of cell {cell['name']}")

    def episodes(self, name: str, key: str) -> dict[str, Any]:
        """A cell's evaluation episodes: index, seed, split, kind, success, failure class, milestones,
        whether a recording is there, and whether its policy is (so it can be opened)."""
        root = self.folder(name)
        cell = self.cell(name, key)
        cdir = self._inside(name, C.cell_dir(root, cell), f"the folder of cell {cell['name']}")
        rows = []
        for e in self._read_episodes(name, cell, cdir):
            seed = int(e["seed"])
            rows.append({"index": int(e["index"]), "seed": seed, "split": split_of(e), "kind": kind_of(e),
                         "success": bool(e.get("success")),
                         "failure": None if e.get("success") else (e.get("failure") or "timeout"),
                         "milestones": e.get("milestones") or {}, "steps": e.get("steps"),
                         "recorded": (cdir / "episodes" / f"eval_{seed:06d}").is_dir()})
        available = self.open_refusal(name, key) is None
        return {"study": name, "cell": key, "name": cell["name"], "variant": cell["variant"], "head": cell["head"],
                "coverage": cell["coverage"], "policy_available": available, "episodes": rows}

    def open_refusal(self, name: str, key: str) -> str | None:
        """Why the episodes of cell ``key`` cannot be opened (its trained policy is not in the study
        folder: a study is shipped without ``train/``), or None when they can. The reason names the
        command that trains the missing policies again and keeps the finished evaluations (the study
        folder relative to the working directory when it lies inside it)."""
        cell = self.cell(name, key)
        served = cell.get("policy")
        if isinstance(served, str) and served.startswith(("ws://", "wss://")):
            return (f"the policy of cell {cell['name']} was served by a policy server ({served}), not trained "
                    f"by the study: start that server again (for a LeRobot checkpoint: `workbench policy "
                    f"serve-lerobot --checkpoint DIR`) and open its episodes with `workbench serve --policy "
                    f"{served}` (docs/policies.md)")
        policy = self._policy_dir(name, cell)
        if policy is not None and (policy / "config.json").is_file():
            return None
        root = self.folder(name)
        try:  # the folder as the command is typed where the workbench was started
            out = root.relative_to(Path.cwd())
        except (ValueError, OSError):  # outside it, or no working directory any more
            out = root
        where = f"no train/{cell['train_key']}/config.json" if "train_key" in cell else "the cell names no train_key"
        return (f"the policy of cell {cell['name']} is not bundled with study {name!r} ({where}): "
                f"re-train it with `stereopatch study run SPEC.toml --out {out} --resume --stop-after train` "
                "(SPEC.toml: the study's spec; the finished evaluations are kept)")

    def open_episode(self, session, name: str, key: str, index: int) -> dict[str, Any]:
        """Register the cell's policy and evaluation episode ``index`` with ``session`` (recording the
        episode first if needed); returns ``{"policy", "episode", "rerun", "outcome_matches"}``."""
        root = self.folder(name)
        cell = self.cell(name, key)
        listing = {e["index"]: e for e in self.episodes(name, key)["episodes"]}
        if index not in listing:
            raise NotFound(f"cell {cell['name']} has no evaluation episode {index}")
        ep = listing[index]
        refusal = self.open_refusal(name, key)
        if refusal is not None:
            raise Conflict(refusal)
        policy_dir = self._policy_dir(name, cell)
        rec_root = self._inside(name, C.cell_dir(root, cell) / "episodes", f"the recordings of cell {cell['name']}")
        rec = self._inside(name, rec_root / f"eval_{ep['seed']:06d}", f"the recording of episode {index}")
        rerun = not rec.is_dir() or _cameras_unplaced(rec)
        matches = True
        if rerun:
            from stereopatch.evaluation.evaluate import Campaign, EpisodeRunner

            seed0 = int(cell["eval"]["seed"])
            n = C.eval_episodes(cell)
            runner = EpisodeRunner(Campaign(str(policy_dir), cell["task"], n, seed0, {"preset": cell["preset"]},
                                            str(rec_root), n_action_steps=cell["eval"].get("n_action_steps")),
                                   overwrite_record=True)
            try:
                r = runner.run(index)
            finally:
                runner.close()
            matches = bool(r.success) == ep["success"] and (ep["success"] or (r.failure or "timeout") == ep["failure"])
        # both lie inside the study folder (checked above), which --study registered: not the data roots
        pol = session.add_policy(policy_dir, confine=False, name=cell["name"])
        ids = session.add_episodes(rec, confine=False)
        return {"policy": pol, "episode": ids[0] if ids else None, "rerun": rerun, "outcome_matches": matches,
                "success": ep["success"], "failure": ep["failure"]}
