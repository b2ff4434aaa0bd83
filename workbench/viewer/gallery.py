"""Gallery panel (failure triage): the episodes of a campaign, a study cell or the recordings, with
thumbnails, outcome, failure class, split and first-close distance; filter and sort; *Open* puts
the episode on screen at the frame where it went wrong, *Open side by side* beside another policy's
rollout of the same start state on one synced timeline (the main Frame slider drives both; the
frame where their actions diverge most is marked). Engine: ``workbench/triage.py``."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import imaging, triage
from ..errors import SessionError
from . import plots
from .panel import NONE, Panel, md_table

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState

THUMBS = "Gallery thumbnails (click one to pick it)"
SIDE = "Side by side (frame t of both rollouts)"
OPEN = "Open at the failure frame"
OPEN_SIDE = "Open side by side (same seed)"
CSV = "Download this table (CSV)"
PAGE = 12  # rows (and thumbnails) per page
TILE_W = 112


@dataclass
class Pair:
    """Two rollouts of one start state on screen: A is the primary episode, B the other policy's."""

    a_episode: str
    b_episode: str
    b_policy: str | None
    distance: list[float]
    frame: int
    label_a: str
    label_b: str


def _known(v: "PanelContext") -> dict[str, Any]:
    s = v.session
    lib = getattr(v.app, "studies", None)
    return {"policies": {n: s.policy_entry(n).path for n in s.policy_names()},
            "studies": dict(lib.folders) if lib is not None else {}, "recordings": s.recordings_dir}


class GalleryPanel(Panel):
    parts = frozenset({"frame"})

    def __init__(self, v: "PanelContext"):
        gui = v.gui
        self.v = v
        self.gallery = triage.gallery_for(v.session)
        self.pair: Pair | None = None
        self.page_rows: list[triage.Row] = []
        self._ids: dict[str, str] = {}  # label -> source id
        self.source = gui.add_dropdown("Source", [NONE])
        self.outcome = gui.add_dropdown("Outcome", list(triage.OUTCOMES), initial_value="failed")
        self.split = gui.add_dropdown("Split", ["all", "seen", "heldout"], initial_value="all")
        self.failure = gui.add_dropdown("Failure class", ["all"], initial_value="all")
        self.sort = gui.add_dropdown("Sort by", list(triage.SORT_KEYS), initial_value="index")
        self.descending = gui.add_checkbox("Descending", False)
        self.page = gui.add_number("Page", 1, min=1, max=100_000, step=1)
        self.summary = gui.add_markdown("")
        self.thumbs = v.pictures.add(gui, label=THUMBS, format="jpeg")
        self.table = gui.add_markdown("")
        self.index = gui.add_number("Episode (index)", 0, min=0, max=1_000_000, step=1)
        self.open = gui.add_button(OPEN)
        self.compare = gui.add_dropdown("Compare with (the same seed)", [NONE])
        self.open_side = gui.add_button(OPEN_SIDE)
        self.msg = gui.add_markdown("")
        self.side = v.pictures.add(gui, label=SIDE, format="jpeg")
        self.plot = v.plots.add("Divergence of the two rollouts", aspect=0.45)
        self.csv = gui.add_button(CSV)
        v.pickable(THUMBS, self._pick)
        v.on_plot_click("divergence", lambda p: v.jump(int(round(p.x))))

        for w in (self.source, self.outcome, self.split, self.failure, self.sort, self.descending, self.page):
            w.on_update(lambda _: self._later(self.show))
        self.open.on_click(lambda _: self._later(self.open_row))
        self.open_side.on_click(lambda _: self._later(lambda: self.open_row(side=True)))
        self.csv.on_click(lambda _: self._later(self.download_csv))
        self._later(self.refresh_sources)

    @staticmethod
    def _later(fn) -> None:
        threading.Thread(target=fn, daemon=True, name="gallery-panel").start()

    # -- listing ---------------------------------------------------------------------------------

    def refresh_sources(self) -> None:
        known = _known(self.v)
        labels: dict[str, str] = {}
        for sid in self.gallery.source_ids(**known):
            try:
                s = self.gallery.source(sid, **known)
            except (triage.TriageError, SessionError):
                continue
            if s.rows:
                labels[f"{s.label}: {sum(not r.success for r in s.rows)} failed"] = sid
        self._ids = labels
        names = list(labels) or [NONE]
        self.source.options = names
        self.compare.options = [NONE] + list(labels)
        if self.source.value not in names:
            self.source.value = names[0]
        self.show()

    def current(self) -> triage.Source | None:
        sid = self._ids.get(self.source.value)
        if sid is None:
            return None
        return self.gallery.source(sid, **_known(self.v))

    def rows(self) -> list[triage.Row]:
        src = self.current()
        if src is None:
            return []
        return triage.select(src.rows, outcome=self.outcome.value, split=self.split.value,
                             failure=self.failure.value, sort=self.sort.value, descending=bool(self.descending.value))

    def show(self) -> None:
        try:
            src = self.current()
        except (triage.TriageError, SessionError) as e:
            self.summary.content = f"**cannot read the source:** {e}"
            return
        if src is None:
            self.summary.content = ("No campaign, study cell or recording to triage yet: run `stereopatch eval ... "
                                    "--record DIR`, serve a study (`--study DIR`) or record live rollouts.")
            return
        fac = triage.facets(src.rows)
        fails = ["all"] + fac["failure"]
        if list(self.failure.options) != fails:
            self.failure.options = fails
            if self.failure.value not in fails:
                self.failure.value = "all"
        rows = self.rows()
        pages = max(1, -(-len(rows) // PAGE))
        p = int(min(max(int(self.page.value), 1), pages))
        self.page_rows = rows[(p - 1) * PAGE:p * PAGE]
        note = f"\n\n*{src.note}*" if src.note else ""
        self.summary.content = (f"**{src.label}**: {len(rows)} of {len(src.rows)} episodes shown "
                                f"(page {p} of {pages}); {sum(not r.success for r in src.rows)} failed{note}")
        self.table.content = self.table_md(self.page_rows)
        if self.page_rows:
            self.index.value = self.page_rows[0].index
        self.v.pictures.show(self.thumbs, lambda: self.mosaic(self.page_rows))

    @staticmethod
    def table_md(rows: list[triage.Row]) -> str:
        body = [[r.index, r.seed if r.seed is not None else "-", r.split or "-", r.outcome if r.success else r.failure,
                 r.first_missed or "-", r.steps if r.steps is not None else "-",
                 f"{100 * r.first_close_m:.1f}" if r.first_close_m is not None else "-",
                 "yes" if r.recording else "no"] for r in rows]
        return md_table(["index", "seed", "split", "outcome", "first missed", "steps", "first close (cm)", "recorded"],
                        body) if rows else "*no episode passes the filters*"

    def mosaic(self, rows: list[triage.Row]) -> np.ndarray:
        """The page's thumbnails: each recorded episode's failure frame (else a grey tile), labelled
        with index, outcome and seed, framed green (success) or red (failure)."""
        if not rows:
            return np.full((24, 24, 3), 255, np.uint8)
        tiles = []
        for r in rows:
            img = None
            if r.recording:
                try:
                    t, _ = triage.episode_failure_frame(r.recording, r)
                    img = triage.thumbnail(r.recording, t, TILE_W)
                except Exception:  # noqa: BLE001 - an unreadable recording shows as not recorded
                    img = None
            if img is None:
                img = np.full((TILE_W // 2, TILE_W, 3), 225, np.uint8)
                imaging.text(img, "not recorded", (6, TILE_W // 4 + 4), scale=imaging.font_scale(12))
            band = np.full((20, img.shape[1], 3), 255, np.uint8)
            imaging.text(band, imaging.fit_text(f"#{r.index} {r.outcome if r.success else r.failure}", img.shape[1] - 4,
                                                imaging.font_scale(12)), (2, 15), scale=imaging.font_scale(12))
            tile = np.concatenate([band, img], 0)
            col = (40, 160, 60) if r.success else (210, 40, 40)
            tile = np.pad(tile, ((3, 3), (3, 3), (0, 0)), constant_values=0)
            tile[:3], tile[-3:], tile[:, :3], tile[:, -3:] = col, col, col, col
            tiles.append(tile)
        h = max(t.shape[0] for t in tiles)
        tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0)), constant_values=255) for t in tiles]
        cols = 6
        self._tile = (tiles[0].shape[1] + 4, h + 4, cols)
        grid_rows = []
        for i in range(0, len(tiles), cols):
            row = tiles[i:i + cols]
            row += [np.full_like(tiles[0], 255)] * (cols - len(row))
            grid_rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in row], 1))
        return np.concatenate(grid_rows, 0)

    def _pick(self, pick: Any) -> None:
        """A click on a thumbnail picks its episode (the index box)."""
        tw, th, cols = getattr(self, "_tile", (TILE_W + 10, 90, 6))
        k = int(pick.y // th) * cols + int(pick.x // tw)
        if 0 <= k < len(self.page_rows):
            self.index.value = self.page_rows[k].index
            self.msg.content = f"picked episode {self.page_rows[k].index}: *{OPEN}* opens it"
        return None

    # -- opening ---------------------------------------------------------------------------------

    def _open(self, src: triage.Source, index: int) -> dict[str, Any]:
        row = triage.row_of(src, index)
        study_open = None
        lib = getattr(self.v.app, "studies", None)
        if src.id.startswith("study:") and lib is not None:
            sname, key = src.id.split(":", 1)[1].split("/", 1)
            study_open = lambda i: lib.open_episode(self.v.session, sname, key, i)  # noqa: E731
        with self.v.session.jobs.job(f"opening {src.id} episode {index}"):
            out = triage.open_row(self.v.session, src, row, study_open=study_open)
        self.gallery.forget(src.id)
        return out

    def open_row(self, side: bool = False) -> None:
        v = self.v
        try:
            src = self.current()
            if src is None:
                self.msg.content = "Pick a source first."
                return
            index = int(self.index.value)
            self.msg.content = f"opening episode {index} of {src.label} ..."
            out = self._open(src, index)
            pair = None
            if side:
                sid_b = self._ids.get(self.compare.value)
                if sid_b is None or sid_b == src.id:
                    self.msg.content = "Pick another source to compare with (a campaign of another policy, same seeds)."
                    return
                b = self.gallery.source(sid_b, **_known(v))
                rb = triage.same_start(src, b, index)
                other = self._open(b, rb.index)
                div = triage.episode_divergence(out["path"], other["path"])
                pair = Pair(out["episode"], other["episode"], other["policy"], div["distance"], div["frame"],
                            f"{out['policy'] or src.label} #{index}", f"{other['policy'] or b.label} #{rb.index}")
                out["frame"], out["why"] = div["frame"], (f"the frame where the two policies' actions diverge most "
                                                          f"({div['max']:.3f} of the action range)")
        except (triage.TriageError, SessionError) as e:
            self.msg.content = f"**cannot open:** {e}"
            return
        self.pair = pair
        v.app.refresh_all()
        v.request("lists")
        v.switch(policy=out["policy"], episode=out["episode"])
        changes: dict[str, Any] = {"frame": int(out["frame"])}
        if pair is not None and pair.b_policy:
            changes["compare"] = pair.b_policy
        v.update_state(**changes)
        v.request("episode")
        how = "recorded again now" if out["rerun"] else "recorded"
        same = "" if out["outcome_matches"] else " (**its outcome differs from the record**)"
        link = v.view_link(policy=out["policy"], episode=out["episode"], frame=out["frame"], tab="Gallery",
                           compare=changes.get("compare"))
        self.msg.content = (f"opened **{out['episode']}** at frame **{out['frame']}**: {out['why']} ({how}{same}) · "
                            f"[link to this view]({link})")
        if pair is None:
            v.plots.clear(self.plot, "open two rollouts side by side to compare them")

    def download_csv(self) -> None:
        src = self.current()
        if src is None:
            return
        name = src.id.replace(":", "_").replace("/", "_") + ".csv"
        self.v.client.send_file_download(name, triage.rows_csv(self.rows()).encode(), save_immediately=True)
        self.msg.content = f"sent **{name}** ({len(self.rows())} rows)"

    # -- the synced timeline ---------------------------------------------------------------------

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        p = self.pair
        if p is None or st.episode != p.a_episode:
            return
        t = int(st.frame)
        v.pictures.show(self.side, lambda: self.side_by_side(p, t))
        v.plots.show(self.plot, lambda: self.figure(p, t))

    def side_by_side(self, p: Pair, t: int) -> np.ndarray:
        s = self.v.session
        pics = []
        for eid, label in ((p.a_episode, p.label_a), (p.b_episode, p.label_b)):
            n = s.frames(eid)
            tt = min(t, n - 1)
            rgb = np.asarray(s.observation(eid, tt).rgb)
            band = np.full((22, rgb.shape[1], 3), 255, np.uint8)
            imaging.text(band, imaging.fit_text(f"{label}  t={tt}", rgb.shape[1] - 4, imaging.font_scale(13)), (2, 16),
                         scale=imaging.font_scale(13))
            pics.append(np.concatenate([band, rgb], 0))
        h = max(x.shape[0] for x in pics)
        pics = [np.pad(x, ((0, h - x.shape[0]), (0, 4), (0, 0)), constant_values=255) for x in pics]
        return np.concatenate(pics, 1)

    @staticmethod
    def figure(p: Pair, t: int) -> plots.Figure:
        n = len(p.distance)
        fig = plots.subplots(1, ["action distance per frame (each dimension over its range)"], 300,
                             "Divergence of the two rollouts (click a frame to go there)", "divergence")
        plots.line(fig, 0, np.arange(n), p.distance, f"{p.label_a} vs {p.label_b}", plots.SERIES[2],
                   mode="lines+markers")
        plots.axes(fig, 0, x={**plots.int_ticks(n), "title": {"text": "frame"}},
                   y={"title": {"text": "distance (fraction of range)"}})
        plots.vline(fig, p.frame, "rgb(214,39,40)", 2, "dash", f"diverge most t={p.frame}")
        plots.vline(fig, t, "magenta", 2)
        return fig
