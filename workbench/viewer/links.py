"""Deep links and keys: the view in the page's URL, and the viewer's keyboard shortcuts.

The query keys of a view (all optional; anything else in the URL, such as viser's ``websocket``, is
left as it is)::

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
from dataclasses import dataclass, field
from typing import Any, Callable
from urllib.parse import parse_qsl, quote, urlencode, urlsplit, urlunsplit

KEYS = ("policy", "episode", "frame", "patch", "tab", "compare")
LINK_LABEL = "view link"
KEY_NAMES = {"ArrowLeft": "left", "ArrowRight": "right", " ": "space", "[": "prev_episode", "]": "next_episode",
             "e": "estop"}
HINT = ("**Keys:** ←/→ frame · space play/pause · `[` / `]` episode · `e` **E-STOP** "
        "(not while typing in a field)")


def query(policy: str | None = None, episode: str | None = None, frame: int | None = None,
          patch: tuple[int, int] | None = None, tab: str | None = None, compare: str | None = None) -> str:
    """The query string (no ``?``) of a view; unset parts are left out."""
    items: list[tuple[str, str]] = []
    for k, v in (("policy", policy), ("episode", episode), ("frame", frame), ("patch", patch), ("tab", tab),
                 ("compare", compare)):
        if v is None or v == "":
            continue
        items.append((k, f"{int(v[0])},{int(v[1])}" if k == "patch" else str(v)))
    return urlencode(items, quote_via=quote, safe=":,/")


def link(base: str, **view: Any) -> str:
    """``base`` (the viewer's URL, which may carry its own query) with the view's keys set (replacing
    any it had), e.g. ``link(url, policy="sp", episode="stack_extract:ep3", frame=12, patch=(4, 7))``."""
    u = urlsplit(base)
    kept = [(k, v) for k, v in parse_qsl(u.query, keep_blank_values=True) if k not in KEYS]
    q = "&".join(x for x in (urlencode(kept, quote_via=quote, safe=":,/"), query(**view)) if x)
    return urlunsplit((u.scheme, u.netloc, u.path or "/", q, ""))


@dataclass
class Restore:
    """What a link asks for, checked: the values that can be applied, and one note per ignored key."""

    policy: str | None = None
    episode: str | None = None
    frame: int | None = None
    patch: tuple[int, int] | None = None
    tab: str | None = None
    compare: str | None = None
    ignored: list[str] = field(default_factory=list)
    asked: bool = False  # the query named at least one view key

    def note(self) -> str:
        return ("link: ignored " + "; ".join(self.ignored) + " (the view opened at the defaults for those)"
                if self.ignored else "")


def parse(q: str, *, policies: list[str], episodes: list[str], frames: Callable[[str], int],
          grid: Callable[[str | None], tuple[int, int] | None], tabs: list[str],
          current_policy: str | None, current_episode: str | None) -> Restore:
    """Check the view keys of query ``q`` (or of a whole URL) against what the server has. ``frames(eid)`` is the episode's
    frame count, ``grid(policy)`` its patch grid. A key that names nothing known, or a value out of
    range, is left out and named in ``ignored``; the rest is applied."""
    r = Restore()
    pairs = parse_qsl(urlsplit(q).query if "?" in q else q, keep_blank_values=True)
    got: dict[str, str] = {}
    for k, v in pairs:
        if k in KEYS:
            got[k] = v
    r.asked = bool(got)

    def ignore(k: str, why: str) -> None:
        r.ignored.append(f"{k}={got[k]!r} ({why})")

    if "policy" in got:
        if got["policy"] in policies:
            r.policy = got["policy"]
        else:
            ignore("policy", "no such policy")
    if "episode" in got:
        if got["episode"] in episodes:
            r.episode = got["episode"]
        else:
            ignore("episode", "no such episode")
    eid = r.episode or current_episode
    if "frame" in got:
        try:
            t = int(got["frame"])
        except ValueError:
            ignore("frame", "not an integer")
        else:
            n = frames(eid) if eid else 0
            if 0 <= t < n:
                r.frame = t
            else:
                ignore("frame", f"out of range 0..{n - 1}" if n else "no episode")
    if "patch" in got:
        g = grid(r.policy or current_policy)
        try:
            rc = tuple(int(x) for x in got["patch"].split(","))
        except ValueError:
            rc = ()
        if len(rc) != 2:
            ignore("patch", "not R,C")
        elif g is None:
            ignore("patch", "no patch grid")
        elif not (0 <= rc[0] < g[0] and 0 <= rc[1] < g[1]):
            ignore("patch", f"outside the {g[0]}x{g[1]} grid")
        else:
            r.patch = (rc[0], rc[1])
    if "tab" in got:
        if got["tab"] in tabs:
            r.tab = got["tab"]
        else:
            ignore("tab", "no such tab")
    if "compare" in got:
        if got["compare"] in policies:
            r.compare = got["compare"]
        else:
            ignore("compare", "no such policy")
    return r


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
