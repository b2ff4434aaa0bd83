"""Readability in a real browser at 1600x1000: the Studies tab's plot is an interactive plotly figure
whose legend reads at 11 px or more (one entry per variant), and table headers break between words
only, never inside one ("outco me"), even in a column narrower than the header."""

from __future__ import annotations

import pytest

from test_browser import READY

pytestmark = pytest.mark.e2e

STUDY_PLOT = """() => { for (const gd of document.querySelectorAll('.js-plotly-plot')) {
  if (!gd.offsetParent || !gd._fullLayout || gd.layout.meta !== 'study') continue;
  const texts = [...gd.querySelectorAll('.legendtext')];
  return {legend_px: gd._fullLayout.legend.font.size, names: texts.map(t => t.textContent),
          shown_px: texts.map(t => parseFloat(getComputedStyle(t).fontSize)), traces: gd.data.length,
          types: [...new Set(gd.data.map(d => d.type))]}; }
  return null; }"""
# a header row as the Rollout tab's recordings table has it, with one long first cell, added to the
# page beside a markdown table of the viewer (so it gets the page's table style); for every header
# word, how many line boxes it takes (1: not broken)
NARROW_TABLE = """() => { const t = [...document.querySelectorAll('table')].find(x => x.offsetParent);
  if (!t) return null;
  const c = t.cloneNode(false);
  c.innerHTML = '<thead><tr><th>recording</th><th>policy</th><th>seed</th><th>outcome</th><th>failure class</th>'
    + '<th>interventions</th><th>minor clips</th></tr></thead><tbody><tr>'
    + '<td>stereopatch_act_stack_extract_seed0_success_and_a_long_tail</td><td>stereopatch_act</td><td>0</td>'
    + '<td>success</td><td>-</td><td>clip 3 · step limit 12 · workspace 2</td><td>0</td></tr></tbody>';
  t.parentElement.appendChild(c);
  const out = {};
  for (const th of c.querySelectorAll('th')) {
    const lh = parseFloat(getComputedStyle(th).lineHeight) || 1.2 * parseFloat(getComputedStyle(th).fontSize);
    const n = th.firstChild, re = /\\S+/g; let m;
    while ((m = re.exec(n.textContent))) {
      const r = document.createRange(); r.setStart(n, m.index); r.setEnd(n, m.index + m[0].length);
      out[m[0]] = Math.round(r.getBoundingClientRect().height / lh); } }
  c.remove();
  return out; }"""
TABLES_HEADERS = """() => [...document.querySelectorAll('th')].filter(th => th.offsetParent).map(th => {
  const lh = parseFloat(getComputedStyle(th).lineHeight) || 1.2 * parseFloat(getComputedStyle(th).fontSize);
  const r = document.createRange(); r.selectNodeContents(th);
  const words = th.textContent.trim().split(/\\s+/).length;
  return [th.textContent.trim(), Math.round(r.getBoundingClientRect().height / lh), words]; })"""


def test_study_plot_is_plotly_with_a_readable_legend_and_headers_break_between_words(browser, study_server, tmp_path):
    ctx = browser.new_context(viewport={"width": 1600, "height": 1000})
    page = ctx.new_page()
    try:
        page.goto(study_server.info["viewer"])
        page.wait_for_selector("canvas", timeout=60_000)
        page.wait_for_function(READY.format(t=0), timeout=120_000)
        page.get_by_role("tab", name="Studies").click()
        page.wait_for_function(f"() => ({STUDY_PLOT})() !== null && ({STUDY_PLOT})().names.length > 0",
                               timeout=60_000)
        fig = page.evaluate(STUDY_PLOT)
        page.screenshot(path=str(tmp_path / "studies.png"))
        assert set(fig["types"]) == {"scatter", "bar"}, fig  # success vs coverage, and the bars per level
        assert fig["legend_px"] >= 11 and min(fig["shown_px"]) >= 11, fig
        assert len(fig["names"]) == len(set(fig["names"])), fig  # one entry per variant
        # every header of the tables on the tab takes as many lines as it has words, at most
        for text, lines, words in page.evaluate(TABLES_HEADERS):
            assert lines <= words, (text, lines)
        # and a header row in columns narrower than its words breaks between words only
        broken = {w: n for w, n in page.evaluate(NARROW_TABLE).items() if n > 1}
        assert broken == {}, broken
    finally:
        ctx.close()
