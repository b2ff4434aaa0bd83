"""The bundled RQ2 study in a real browser: its cells ship no policies, so the Studies tab's *Open*
is disabled and says why and how to get them (never an enabled button that answers "re-train it")."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import httpx
import pytest
from servers import Served

from test_browser import _open_viewer

from workbench.viewer.studies import OPEN_LABEL

pytestmark = pytest.mark.e2e

BUNDLED = Path(__file__).resolve().parents[2] / "sample_data" / "studies" / "rq2"


def test_open_is_disabled_with_the_reason_for_the_bundled_study(page, e2e_data, tmp_path):
    root = tmp_path / "rq2"
    shutil.copytree(BUNDLED, root)  # never touch the bundled data itself
    assert not (root / "train").exists() or not any((root / "train").glob("*/config.json"))
    with Served(["--policy", str(e2e_data["policies"] / "tiny_sp"), "--episodes", str(e2e_data["stack"]),
                 "--no-warm", "--study", str(root)]) as s:
        _open_viewer(page, s)
        page.get_by_role("tab", name="Studies", exact=True).click()
        page.wait_for_function("() => document.body.innerText.includes('Open is disabled:')", timeout=120_000)
        button = page.get_by_role("button", name=OPEN_LABEL)
        assert button.is_disabled()
        text = page.inner_text("body")
        cells = json.loads((root / "study.json").read_text())["cells"]
        assert any(f"the policy of cell {json.loads((root / 'cells' / k / 'cell.json').read_text())['name']} "
                   "is not bundled" in text for k in cells)
        assert f"--out {root.resolve()} --resume --stop-after train" in text
        button.click(force=True)  # a click on the disabled button opens nothing
        page.wait_for_timeout(1500)
        after = page.inner_text("body")
        assert "cannot open" not in after and "opened " not in after
        names = [p["name"] for p in httpx.get(s.api + "/api/policies", timeout=30).json()["policies"]]
        assert names == ["tiny_sp"]  # nothing was registered
        page.screenshot(path=str(tmp_path / "studies_bundled.png"), full_page=True)
    assert not [e for e in page.errors if "pageerror" in e]
