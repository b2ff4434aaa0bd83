"""The Closed loop tab in a real browser: a patch set outside the grid is refused with the reason,
then a small probe (the scripted expert, two start states, the middle cells occluded) is started
from the tab, runs in the background and shows both arms and the paired difference with its
Newcombe interval and McNemar's p: the numbers the test computes by hand from the arms' results
files (both arms on the same reset seeds)."""

from __future__ import annotations

import math
import re
import tempfile

import pytest

from servers import Served
from test_browser import IMG_FINGERPRINT, READY
from test_views import _choose
from workbench.deeplinks import link
from workbench.viewer.closed_loop import CELLS, START

pytestmark = pytest.mark.e2e

Z = 1.959963984540054
CHART = "Both arms and the paired difference"
# the cells of the shown table row whose first cell is the given text
ROW = """(first) => { for (const tr of document.querySelectorAll('tr')) { const c = [...tr.children];
  if (tr.offsetParent && c.length && c[0].textContent.trim() === first) return c.map(x => x.textContent.trim()); }
  return null; }"""


@pytest.fixture(scope="module")
def probe_server(e2e_data):
    rec = tempfile.mkdtemp(prefix="closed-loop-panel-")
    s = Served(["--policy", str(e2e_data["policies"] / "tiny_sp"), "--episodes", str(e2e_data["stack"]),
                "--recordings", rec])
    s.rec = rec
    try:
        yield s
    finally:
        s.stop()


def _has(page, text: str, timeout: int = 60_000) -> None:
    page.wait_for_function("(t) => document.body.innerText.includes(t)", arg=text, timeout=timeout)


def _set(page, label: str, value: str) -> None:
    """Type ``value`` into the GUI field labelled ``label`` (the input beside the label), then leave it."""
    box = page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div[1]/following-sibling::*//input").first
    box.fill(value)
    box.press("Tab")


def _wilson(k: int, n: int) -> tuple[float, float]:
    p, den = k / n, 1 + Z * Z / n
    c = (p + Z * Z / (2 * n)) / den
    h = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def _by_hand(ctl: list[bool], itv: list[bool]) -> tuple[float, float, float, float]:
    """difference, Newcombe's (method 10) interval and McNemar's exact p of intervention - control."""
    n = len(ctl)
    e = sum(a and b for a, b in zip(ctl, itv))
    b = sum(a and not t for a, t in zip(ctl, itv))
    c = sum(t and not a for a, t in zip(ctl, itv))
    h = n - e - b - c
    p1, p2 = (e + c) / n, (e + b) / n
    (l1, u1), (l2, u2) = _wilson(e + c, n), _wilson(e + b, n)
    den = (e + c) * (b + h) * (e + b) * (c + h)
    phi = (e * h - b * c) / math.sqrt(den) if den else 0.0
    d = p1 - p2
    lo = d - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    hi = d + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    m = b + c
    p = 1.0 if m == 0 else min(1.0, 2 * sum(math.comb(m, k) for k in range(min(b, c) + 1)) / 2 ** m)
    return d, max(-1.0, lo), min(1.0, hi), p


def test_start_a_probe_from_the_tab_and_read_its_paired_interval(page, probe_server, tmp_path):
    from pathlib import Path

    from stereopatch.evaluation.paired import arm_paths
    from stereopatch.evaluation.results import read_results

    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(link(probe_server.info["viewer"], tab="Closed loop"))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=0), timeout=120_000)
    _has(page, "No closed-loop probe yet")
    _choose(page, "Probe policy", "expert")
    _choose(page, "Intervention", "occlude")
    # the expert's patch grid is 10x20: a row 99 is refused, nothing starts
    _set(page, CELLS, "0,0,99,1")
    page.get_by_role("button", name=START, exact=True).click()
    _has(page, "cannot start the probe: patch set 0,0,99,1 is outside the 10x20 patch grid")
    assert not (Path(probe_server.rec) / ".closed-loop").exists()

    _set(page, CELLS, "1,4,8,15")
    _set(page, "Start states", "2")
    _set(page, "First seed", "100000")
    page.get_by_role("button", name=START, exact=True).click()
    _has(page, "started probe ")
    _has(page, "state finished", timeout=300_000)
    _has(page, "95% interval (Newcombe)")
    page.wait_for_function(f"() => ({IMG_FINGERPRINT})({CHART!r}) !== null", timeout=60_000)
    body = page.inner_text("body")
    pid = re.search(r"started probe (\S+)", body).group(1)
    paths = arm_paths(Path(probe_server.rec) / ".closed-loop" / pid / "probe.json")
    rc, ri = read_results(paths["control"]), read_results(paths["intervention"])
    assert [r.seed for r in rc.episodes] == [r.seed for r in ri.episodes] == [100000, 100001]
    ctl, itv = [r.success for r in rc.episodes], [r.success for r in ri.episodes]
    d, lo, hi, p = _by_hand(ctl, itv)
    cells = page.evaluate(ROW, "all")
    assert cells == ["all", f"{sum(ctl)}/2", f"{sum(itv)}/2", f"{100 * d:+.1f}",
                         f"[{100 * lo:+.1f}, {100 * hi:+.1f}]", f"{p:.4g}",
                         f"{sum(a and not b for a, b in zip(ctl, itv))} / {sum(b and not a for a, b in zip(ctl, itv))}"], \
        cells
    assert "done control 2, intervention 2" in body and "100000" in body and "100001" in body
    page.screenshot(path=str(tmp_path / "closed_loop.png"), full_page=True)
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []


def test_resume_an_unfinished_probe_from_the_tab(page, probe_server):
    """A probe stopped with its server (its settings and the control arm's first episode) is listed
    as unfinished; Resume runs only the episodes its arms lack, on the same seeds."""
    import json
    from pathlib import Path

    from stereopatch.evaluation.evaluate import SerialExecutor, run_campaign
    from stereopatch.evaluation.paired import ProbeRunner, arm_paths, build_paired
    from stereopatch.evaluation.results import read_results
    from workbench.viewer.closed_loop import PROBE, RESUME

    folder = Path(probe_server.rec) / ".closed-loop" / "stopped-expert-occlude"
    folder.mkdir(parents=True)
    paired = build_paired("expert", "stack_extract", "occlude", 2, 200000, cells="1,4,8,15")
    (folder / "settings.json").write_text(json.dumps({"policy": "expert", "task": "stack_extract", "episodes": 2,
                                                      "seed": 200000, "intervention": paired.intervention.to_dict()}))
    paths = arm_paths(folder / "probe.json")
    run_campaign(paired.arm("control"), paths["control"], executor=SerialExecutor(ProbeRunner), progress=False,
                 fsync=False)
    paths["control"].write_text("\n".join(paths["control"].read_text().splitlines()[:2]) + "\n")

    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(link(probe_server.info["viewer"], tab="Closed loop"))
    page.wait_for_selector("canvas", timeout=60_000)
    page.wait_for_function(READY.format(t=0), timeout=120_000)
    _choose(page, PROBE, folder.name)
    _has(page, "state unfinished; done control 1, intervention 0")
    _has(page, "No finished pair yet.")
    page.get_by_role("button", name=RESUME, exact=True).click()
    _has(page, f"resumed probe {folder.name}")
    _has(page, "state finished; done control 2, intervention 2", timeout=300_000)
    _has(page, "95% interval (Newcombe)")
    runs = json.loads((folder / "probe.json").read_text())["runs"]
    assert (runs["control"]["episodes_resumed"], runs["control"]["episodes_run"]) == (1, 1)
    assert runs["intervention"]["episodes_run"] == 2
    assert [r.seed for r in read_results(paths["intervention"]).episodes] == [200000, 200001]
    assert page.get_by_role("button", name=RESUME, exact=True).is_disabled()  # nothing left to resume
    assert not [e for e in page.errors if "pageerror" in e]
    assert page.gate.outside == []
