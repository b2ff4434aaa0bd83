"""The recordings root in a real browser: live runs of ``workbench serve --recordings DIR`` record
there, the Rollout tab's "recorded:" line names only the current run's files (never the previous
run's while a new one records), and after a restart the recordings are listed again, with their
interventions and minor clips (counted apart) as the recordings hold them."""

from __future__ import annotations

import httpx
import pytest
from servers import Served

from test_browser import _open_viewer

pytestmark = pytest.mark.e2e

LINES = """() => [...document.querySelectorAll('p')].map(p => p.innerText)
  .filter(t => t.includes('recording: ') || t.includes('recorded: '))"""


def _post(s, path: str, **body) -> dict:
    r = httpx.post(s.api + path, json=body or None, timeout=60)
    assert r.status_code == 200, r.text
    return r.json()


def _line(page, text: str) -> str:
    page.wait_for_function(f"(t) => ({LINES})().some(l => l.includes(t))", arg=text, timeout=90_000)
    return next(l for l in page.evaluate(LINES) if text in l)


def test_runs_record_under_the_root_the_line_is_the_current_runs_and_a_restart_lists_them(page, e2e_data, tmp_path):
    root = tmp_path / "rec"
    args = ["--policy", str(e2e_data["policies"] / "tiny_sp"), "--episodes", str(e2e_data["stack"]), "--no-warm",
            "--recordings", str(root)]
    with Served(args) as s:
        _open_viewer(page, s)
        page.get_by_role("tab", name="Rollout", exact=True).click()
        _post(s, "/api/rollout/start", env="sim:stack_extract", policy="expert", seed=5, rate=0, max_steps=4)
        first = "rec:expert_stack_extract_seed5_unfinished"
        _line(page, f"recorded: {first} (in the episode list)")
        assert (root / "expert_stack_extract_seed5_unfinished" / "manifest.json").is_file()
        # a second run, paused: its own folder is named, nothing of the first run's files
        _post(s, "/api/rollout/start", env="sim:stack_extract", policy="expert", seed=6, rate=0, start_paused=True)
        try:
            line = _line(page, "recording: expert_stack_extract_seed6_incomplete")
            assert "seed5" not in line, line
        finally:
            _post(s, "/api/rollout/stop")
        line = _line(page, "recorded: rec:expert_stack_extract_seed6_stopped (in the episode list)")
        assert "seed5" not in line, line
    page.close()

    # the restart: both recordings are there, listed in the Rollout tab and in the episode list
    pg = page.context.new_page()
    with Served(args) as s:
        _open_viewer(pg, s)
        pg.get_by_role("tab", name="Rollout", exact=True).click()
        pg.wait_for_function("() => document.body.innerText.includes('expert_stack_extract_seed5_unfinished') && "
                             "document.body.innerText.includes('expert_stack_extract_seed6_stopped')", timeout=60_000)
        ids = {e["id"] for e in httpx.get(s.api + "/api/episodes", timeout=30).json()["episodes"]}
        assert {first, "rec:expert_stack_extract_seed6_stopped"} <= ids
        # the table's interventions and minor clips (tiny clips counted apart) are the recordings' own
        api = {r["name"]: r for r in httpx.get(s.api + "/api/rollout/status", timeout=30).json()["recordings"]}
        table = pg.evaluate("""() => { const t = [...document.querySelectorAll('table')].find(t => t.innerText.includes('minor clips'));
            return t ? [...t.querySelectorAll('tbody tr')].map(r => [...r.cells].map(c => c.innerText.trim())) : null; }""")
        assert table, "no recordings table with a minor clips column"
        for cells in table:
            row = api[cells[0]]
            assert cells[2:4] == [str(row["seed"]), row["outcome"]] and cells[6] == str(row.get("clip_minor") or 0), cells
