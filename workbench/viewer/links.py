"""Deep links and keys: the view in the page's URL, and the viewer's keyboard shortcuts.

The query keys of a view (all optional; anything else in the URL, such as viser's ``websocket``, is
left as it is; built and checked by ``workbench/deeplinks.py``)::

    policy=NAME  episode=ID  frame=T  patch=R,C  tab=NAME  compare=NAME

viser's client builds its websocket URL from the page URL without the query, so the server never
sees the query by itself. The viewer sends :func:`script` to each browser tab (as it sends the click
relay): on load it sends the page's URL through the relay's hidden input (``url|<nonce>|<url>``),
the server restores that view (:func:`parse`: unknown names and out-of-range values are ignored and
named on the status line), and from then on the server writes the view's query into a second hidden
input which the script copies into the address bar with ``history.replaceState`` (no reload, no
history entry). The script also clicks the linked tab once it exists, and turns keys into relay
messages (``key|<name>|<nonce>``): left/right frame, space play/pause, ``[``/``]`` previous/next
episode, ``e`` e-stop. Keys typed into a text field, a dropdown's search or any editable element are
left alone. Links to rerun's web viewer (``/api/recordings/<id>/viewer``) get ``target=_blank
rel=noopener`` (viser's markdown has no attribute for it).
"""

from __future__ import annotations

import json

from ..deeplinks import KEYS, Restore, link, parse, query  # noqa: F401 - the viewer's names for them

LINK_LABEL = "view link"
KEY_NAMES = {"ArrowLeft": "left", "ArrowRight": "right", " ": "space", "[": "prev_episode", "]": "next_episode",
             "e": "estop"}
HINT = ("**Keys:** ←/→ frame · space play/pause · `[` / `]` episode · `e` **E-STOP** "
        "(not while typing in a field)")


_JS = r"""
(() => {
  const OUT = __OUT__, KEYMAP = __KEYS__;
  const w = window;
  w.__wbLinkOut = OUT;
  const st = document.getElementById('wb-link-style') || document.createElement('style');
  st.id = 'wb-link-style';
  st.textContent = `div:has(> div.mantine-Flex-root label[for="${OUT}"]) { display: none !important; }`;
  if (!st.parentNode) document.head.appendChild(st);
  if (w.__wbLinks) return;
  w.__wbLinks = true;
  const linked = new URLSearchParams(window.location.search);
  let sent = false, tabTries = 0;
  const wantTab = linked.get('tab');
  const outValue = () => {
    const lab = document.querySelector(`label[for="${w.__wbLinkOut}"]`);
    const row = lab && lab.closest('.mantine-Flex-root');
    const inp = row && row.querySelector('input');
    return inp ? inp.value : null;
  };
  const tick = () => {
    for (const a of document.querySelectorAll('a[href*="/api/recordings/"]')) {  // rerun's viewer: a new tab
      if (/\/viewer(\?|$)/.test(a.getAttribute('href') || '') && a.target !== '_blank') {
        a.target = '_blank'; a.rel = 'noopener';
      }
    }
    if (!sent) {
      if (!w.__wbSend) return;
      sent = w.__wbSend('url|' + Date.now() + '|' + window.location.href.split('#')[0]);
      return;
    }
    if (wantTab && tabTries >= 0 && tabTries < 100) {
      tabTries++;
      const tab = [...document.querySelectorAll('[role="tab"]')].find(t => t.textContent.trim() === wantTab);
      if (tab && tab.getAttribute('aria-selected') === 'true') tabTries = -1;
      else if (tab) {  // the whole press (the tab reacts to the pointer, not to click() alone)
        for (const ty of ['pointerdown', 'mousedown', 'pointerup', 'mouseup', 'click']) {
          const E = ty.startsWith('pointer') ? PointerEvent : MouseEvent;
          tab.dispatchEvent(new E(ty, {bubbles: true, cancelable: true, view: window, button: 0}));
        }
      }
    }
    const q = outValue();
    if (q === null || q === '') return;
    const now = new URLSearchParams(window.location.search);
    for (const k of __VIEWKEYS__) now.delete(k);
    const want = new URLSearchParams(q);
    for (const [k, v] of want) now.set(k, v);
    const s = now.toString().replace(/%3A/gi, ':').replace(/%2C/gi, ',').replace(/%2F/gi, '/');
    if ('?' + s !== window.location.search) {
      window.history.replaceState(window.history.state, '', window.location.pathname + '?' + s);
    }
  };
  setInterval(tick, 200);
  const typing = (el) => {
    if (!el || el === document.body) return false;
    const tag = (el.tagName || '').toLowerCase();
    return tag === 'input' || tag === 'textarea' || tag === 'select' || el.isContentEditable;
  };
  document.addEventListener('keydown', (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey || e.repeat && e.key === 'e') return;
    const name = KEYMAP[e.key];
    if (!name || typing(e.target) || !w.__wbSend) return;
    const role = e.target && e.target.getAttribute ? e.target.getAttribute('role') : null;
    if (role === 'slider' && (name === 'left' || name === 'right')) return;  // the slider steps itself
    e.preventDefault();
    w.__wbSend('key|' + name + '|' + Date.now() + Math.random().toString().slice(2, 6));
  }, true);
})();
"""


def script(out_uuid: str) -> str:
    """The browser script (needs the click relay's ``__wbSend``) for the hidden link input ``out_uuid``."""
    return (_JS.replace("__OUT__", json.dumps(out_uuid)).replace("__KEYS__", json.dumps(KEY_NAMES))
            .replace("__VIEWKEYS__", json.dumps(list(KEYS))))
