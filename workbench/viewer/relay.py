"""Clicks on GUI images and plots, relayed from the browser to the server.

viser's GUI images and plotly figures have no click events on the server side. The viewer sends
this script to each browser tab once (viser runs it as it runs plotly.js): it listens for clicks on
the GUI images whose label is *pickable* and for plotly clicks on figures whose ``layout.meta``
names them, and writes ``<what>|<x>|<y>|<width>|<height>|<nonce>`` into a hidden GUI text input, so
the click arrives through viser's own websocket as an ordinary GUI update (same origin, same token
checks). ``x``/``y`` are in the image's own pixels (its natural size ``width`` x ``height``), or the
clicked data coordinates of a plot (``what = "plot:<meta>"``, width and height 0). The server maps
them to reference-image pixels with the layout it drew (:class:`Pick`). When the browser shows
another tab the script sends ``tab:<name>`` (the server adds and fills that tab's plots then). The
mouse moving over a pickable picture sends ``hover:<label>`` the same way (at most every 120 ms;
``hover.py`` answers with the read-out line). During playback it counts the RGB picture's redraws
(its ``load`` events, over the last 2 s) and sends ``fps:<rate>`` twice a second: the status line
shows the rate the browser draws, beside the rate the server sent. Each plot gets an *SVG* button beside its toolbar's
PNG one (``Plotly.downloadImage``, named after the figure's ``layout.meta``), and each table a *Save
table as CSV* button under it (the cells as shown, made into a file in the page).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

RELAY_LABEL = "pick relay"

_JS = r"""
(() => {
  const RELAY = __RELAY__, LABELS = __LABELS__, DRAWN = __DRAWN__;
  const w = window;
  w.__wbRelay = RELAY; w.__wbLabels = new Set(LABELS); w.__wbTabs = '';
  if (!document.getElementById('wb-style')) {
    const st = document.createElement('style');
    st.id = 'wb-style';
    document.head.appendChild(st);
  }
  document.getElementById('wb-style').textContent =
    `div:has(> div.mantine-Flex-root label[for="${RELAY}"]) { display: none !important; }
     .wb-pickable { cursor: crosshair; outline: 1px dashed rgba(200,0,200,0.35); }
     .mantine-Table-table { table-layout: auto; max-width: 100%; }
     .mantine-Table-table td, .mantine-Table-table th { overflow-wrap: anywhere; }
     .js-plotly-plot { position: relative; }
     .wb-save-csv { font: 11px sans-serif; margin: 2px 0 6px; padding: 1px 6px; border: 1px solid rgb(190,190,190);
                    border-radius: 3px; background: white; color: rgb(60,60,60); cursor: pointer; }
     .wb-save-svg { position: absolute; top: 2px; right: 34px; z-index: 1002; font: 11px sans-serif;
                    padding: 1px 5px; border: 1px solid rgb(190,190,190); border-radius: 3px;
                    background: white; color: rgb(60,60,60); cursor: pointer; opacity: 0.85; }`;
  if (w.__wbInstalled) return;
  w.__wbInstalled = true;
  const send = (text) => {
    const lab = document.querySelector(`label[for="${w.__wbRelay}"]`);
    const row = lab && lab.closest('.mantine-Flex-root');
    const inp = row && row.querySelector('input');
    if (!inp) return false;
    const set = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set;
    set.call(inp, text);
    inp.dispatchEvent(new Event('input', {bubbles: true}));
    return true;
  };
  w.__wbSend = send;
  const labelOf = (img) => {
    const p = img.parentElement && img.parentElement.previousElementSibling;
    return p ? p.textContent.trim() : '';
  };
  document.addEventListener('click', (e) => {
    const img = e.target && e.target.closest ? e.target.closest('img') : null;
    if (!img || !img.naturalWidth) return;
    const label = labelOf(img);
    if (!w.__wbLabels.has(label)) return;
    const r = img.getBoundingClientRect();
    const x = (e.clientX - r.left) * img.naturalWidth / r.width;
    const y = (e.clientY - r.top) * img.naturalHeight / r.height;
    if (hoverTimer) { clearTimeout(hoverTimer); hoverTimer = null; }  // the click is the last word
    send([label, x.toFixed(2), y.toFixed(2), img.naturalWidth, img.naturalHeight, Date.now()].join('|'));
  }, true);
  let hoverAt = 0, hoverKey = '', hoverLast = null, hoverTimer = null;  // hover read-outs (hover.py)
  const hoverSend = () => {
    hoverTimer = null;
    if (!hoverLast || hoverLast[0] === hoverKey) return;
    hoverAt = Date.now(); hoverKey = hoverLast[0];
    send(hoverLast[1].concat([hoverAt]).join('|'));
  };
  document.addEventListener('mousemove', (e) => {
    const img = e.target && e.target.closest ? e.target.closest('img') : null;
    if (!img || !img.naturalWidth) return;
    const label = labelOf(img);
    if (!w.__wbLabels.has(label)) return;
    const r = img.getBoundingClientRect();
    const x = (e.clientX - r.left) * img.naturalWidth / r.width;
    const y = (e.clientY - r.top) * img.naturalHeight / r.height;
    hoverLast = [label + '|' + Math.floor(x) + '|' + Math.floor(y),
                 ['hover:' + label, x.toFixed(2), y.toFixed(2), img.naturalWidth, img.naturalHeight]];
    const wait = 120 - (Date.now() - hoverAt);  // at most one per 120 ms; the last position always goes
    if (wait <= 0) hoverSend(); else if (!hoverTimer) hoverTimer = setTimeout(hoverSend, wait);
  }, true);
  const drawnAt = [];  // the RGB picture's redraws (each a new image decoded): the rate the page draws
  document.addEventListener('load', (e) => {
    const img = e.target;
    if (img instanceof HTMLImageElement && img.offsetParent && labelOf(img) === DRAWN) drawnAt.push(performance.now());
  }, true);
  setInterval(() => {
    const now = performance.now();
    while (drawnAt.length && now - drawnAt[0] > 2000) drawnAt.shift();
    if (drawnAt.length < 3 || now - drawnAt[drawnAt.length - 1] > 1000) return;  // not playing
    const fps = (drawnAt.length - 1) * 1000 / (drawnAt[drawnAt.length - 1] - drawnAt[0]);
    send(['fps:' + fps.toFixed(2), 0, 0, 0, 0, Date.now()].join('|'));
  }, 500);
  const tabs = () => {  // the tabs shown: the server draws a tab's plots once it is shown
    const now = [...document.querySelectorAll('[role="tab"][aria-selected="true"]')].map(t => t.textContent.trim());
    const key = now.join('\n');
    if (key === w.__wbTabs) return;
    const before = new Set(w.__wbTabs.split('\n'));
    let ok = true;
    for (const name of now) {
      if (!before.has(name) && name) ok = send(['tab:' + name, 0, 0, 0, 0, Date.now()].join('|')) && ok;
    }
    if (ok) w.__wbTabs = key;  // else tried again on the next tick
  };
  document.addEventListener('click', (e) => {
    if (e.target && e.target.closest && e.target.closest('[role="tab"]')) setTimeout(tabs, 0);
  }, true);
  const mark = () => {
    tabs();
    for (const img of document.querySelectorAll('img')) {
      if (w.__wbLabels.has(labelOf(img))) img.classList.add('wb-pickable');
    }
    for (const tb of document.querySelectorAll('table.mantine-Table-table')) {  // every table: a CSV button
      if (tb.nextElementSibling && tb.nextElementSibling.classList.contains('wb-save-csv')) continue;
      const b = document.createElement('button');
      b.className = 'wb-save-csv'; b.textContent = 'Save table as CSV';
      b.addEventListener('click', () => {
        const q = (t) => /[",\n]/.test(t) ? '"' + t.replace(/"/g, '""') + '"' : t;
        const text = [...tb.querySelectorAll('tr')].map(tr => [...tr.querySelectorAll('th,td')]
          .map(c => q(c.innerText.trim())).join(',')).join('\n') + '\n';
        const a = document.createElement('a');
        a.href = URL.createObjectURL(new Blob([text], {type: 'text/csv'}));
        const head = [...tb.querySelectorAll('th')].slice(0, 2).map(c => c.innerText.trim()).join('_');
        a.download = 'table_' + (head.replace(/[^A-Za-z0-9_.-]+/g, '_') || 'rows') + '.csv';
        document.body.appendChild(a); a.click(); a.remove();
        setTimeout(() => URL.revokeObjectURL(a.href), 10000);
      });
      tb.insertAdjacentElement('afterend', b);
    }
    for (const gd of document.querySelectorAll('.js-plotly-plot')) {
      if (w.Plotly && w.Plotly.downloadImage && !gd.querySelector(':scope > .wb-save-svg')) {
        const b = document.createElement('button');  // beside the toolbar's PNG button: the plot as SVG
        b.className = 'wb-save-svg'; b.textContent = 'SVG'; b.title = 'Download plot as SVG';
        b.addEventListener('click', (e) => {
          e.stopPropagation();
          const name = String((gd.layout && gd.layout.meta) || 'plot').replace(/[^A-Za-z0-9_.-]+/g, '_');
          w.Plotly.downloadImage(gd, {format: 'svg', filename: name});
        });
        gd.appendChild(b);
      }
      if (gd.__wbClick || !gd.on) continue;
      gd.__wbClick = true;
      gd.on('plotly_click', (ev) => {
        const pt = ev && ev.points && ev.points[0];
        const meta = gd.layout && gd.layout.meta;
        if (!pt || !meta) return;
        send(['plot:' + meta, Number(pt.x).toFixed(3), Number(pt.y).toFixed(4), 0, 0, Date.now()].join('|'));
      });
    }
  };
  setInterval(mark, 400);
})();
"""


def script(relay_uuid: str, labels: list[str], drawn: str = "") -> str:
    """The browser script for the hidden input ``relay_uuid``, the pickable image ``labels`` and the
    picture ``drawn`` whose redraws the page counts during playback (``fps:<rate>``)."""
    return (_JS.replace("__RELAY__", json.dumps(relay_uuid)).replace("__LABELS__", json.dumps(sorted(set(labels))))
            .replace("__DRAWN__", json.dumps(drawn)))


@dataclass(frozen=True)
class Pick:
    """One relayed click: ``what`` (an image label or ``plot:<meta>``), ``x``, ``y`` (image pixels of the
    picture as drawn, or plot data coordinates) and the picture's natural ``width`` x ``height``."""

    what: str
    x: float
    y: float
    width: int
    height: int

    @staticmethod
    def parse(text: str) -> "Pick | None":
        parts = str(text).split("|")
        if len(parts) < 5:
            return None
        try:
            return Pick(parts[0], float(parts[1]), float(parts[2]), int(float(parts[3])), int(float(parts[4])))
        except ValueError:
            return None


def image_pixel(x: float, y: float, origin: tuple[float, float], scale: float,
                hw: tuple[int, int]) -> tuple[float, float] | None:
    """The reference-image pixel (integer = pixel centre) under picture pixel ``(x, y)`` of a picture
    that shows the image scaled by ``scale`` with its top-left corner at ``origin``; None outside."""
    u = (x - origin[0]) / scale - 0.5
    v = (y - origin[1]) / scale - 0.5
    H, W = hw
    if not (-0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5):
        return None
    return float(u), float(v)
