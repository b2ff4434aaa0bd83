"""Deep links (workbench/deeplinks.py): the query a view writes is the one a link restores, the
viewer's own query keys are kept, and every bad key is named with its reason."""

from __future__ import annotations

from urllib.parse import parse_qs, urlsplit

from workbench import deeplinks as links

POLICIES, EPISODES, TABS = ["sp", "sp g2"], ["stack_extract:ep0", "stack_extract:ep1"], ["Images", "Attention"]


def _parse(q: str, **kw):
    args = dict(policies=POLICIES, episodes=EPISODES, frames=lambda eid: {"stack_extract:ep0": 5}.get(eid, 12),
                grid=lambda pol: (4, 8) if pol == "sp" else (2, 4), tabs=TABS, current_policy="sp",
                current_episode="stack_extract:ep0")
    args.update(kw)
    return links.parse(q, **args)


def test_a_link_round_trips_and_keeps_the_viewers_own_keys():
    base = "http://127.0.0.1:8000/viewer/?websocket=ws://127.0.0.1:8000/viewer/ws&frame=3"
    url = links.link(base, policy="sp g2", episode="stack_extract:ep1", frame=11, patch=(1, 3), tab="Attention",
                     compare="sp")
    u = urlsplit(url)
    assert (u.scheme, u.netloc, u.path) == ("http", "127.0.0.1:8000", "/viewer/")
    assert parse_qs(u.query) == {"websocket": ["ws://127.0.0.1:8000/viewer/ws"], "policy": ["sp g2"],
                                 "episode": ["stack_extract:ep1"], "frame": ["11"], "patch": ["1,3"],
                                 "tab": ["Attention"], "compare": ["sp"]}  # the old frame replaced
    r = _parse(url)
    assert (r.policy, r.episode, r.frame, r.patch, r.tab, r.compare) == ("sp g2", "stack_extract:ep1", 11, (1, 3),
                                                                          "Attention", "sp")
    assert r.asked and r.ignored == [] and r.note() == ""
    # the frame's range is the linked episode's (12 frames), the patch's grid the linked policy's (2x4)
    assert _parse(links.query(episode="stack_extract:ep1", frame=11)).frame == 11
    assert _parse(links.query(frame=11)).ignored == ["frame='11' (out of range 0..4)"]
    assert _parse(links.query(policy="sp g2", patch=(1, 5))).ignored == ["patch='1,5' (outside the 2x4 grid)"]


def test_a_bad_link_names_every_key_it_ignored_and_no_link_asks_nothing():
    r = _parse("?policy=nope&episode=x&frame=abc&patch=1&tab=Nope&compare=zz&darkMode=1")
    assert (r.policy, r.episode, r.frame, r.patch, r.tab, r.compare) == (None,) * 6
    assert r.ignored == ["policy='nope' (no such policy)", "episode='x' (no such episode)",
                         "frame='abc' (not an integer)", "patch='1' (not R,C)", "tab='Nope' (no such tab)",
                         "compare='zz' (no such policy)"]
    assert r.note().startswith("link: ignored policy='nope' (no such policy); episode='x'")
    assert _parse("?frame=-1").ignored == ["frame='-1' (out of range 0..4)"]
    none = _parse("http://127.0.0.1:8080/?darkMode=1")
    assert not none.asked and none.ignored == []
