"""The viewer's readability pieces without a browser: what it opens on, where a click on a GUI image
lands, colour bars on every map picture, and the plot figures (axis titles, integer ticks, legends
above the data, one y-scale for compared curves)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
from tests_e2e_helpers import colorbar_strips  # noqa: E402

from workbench import imaging  # noqa: E402
from workbench.viewer import defaults, plots, relay  # noqa: E402


# -- what the viewer opens on ---------------------------------------------------------------------

def test_grasp_frame_is_the_first_closing_command():
    acts = np.zeros((10, 4))
    acts[6:, 3] = 1.0
    assert defaults.grasp_frame(acts, ["x", "y", "z", "gripper"]) == 6
    assert defaults.grasp_frame(acts, ["x", "y", "z", "w"]) is None  # no gripper dimension
    assert defaults.grasp_frame(np.zeros((5, 4)), ["x", "y", "z", "gripper"]) is None  # never closes


def _closing_episode(path: Path, close_at: int, grasp_xyz: tuple[float, float, float]) -> Path:
    from app_toys import H, W, camera

    from stereopatch.data.store import EpisodeMeta, EpisodeWriter

    meta = EpisodeMeta(fps=10, task="stack_extract", cameras={"rgb": camera()},
                       state_names=["x", "y", "z", "opening"], action_names=["x", "y", "z", "gripper"])
    with EpisodeWriter(path, meta, fsync=False) as w:
        for t in range(close_at + 3):
            xyz = grasp_xyz if t == close_at else (0.0, 0.0, 0.3)
            w.append({"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.ones((H, W), np.float32),
                      "wrist": np.zeros((16, 16, 3), np.uint8), "state": np.array([*xyz, 0.04], np.float32),
                      "action": np.array([*xyz, 1.0 if t >= close_at else 0.0], np.float32)})
    return path


def test_defaults_open_on_stereopatch_act_before_the_grasp_on_the_stack(app_data, tmp_path):
    from workbench.session import Session

    eps = tmp_path / "eps"
    _closing_episode(eps / "a_never", 0, (0.0, 0.0, 0.3))  # closes at frame 0: LEAD frames before clip to 0
    _closing_episode(eps / "b_grasp", 5, (0.02, -0.01, 0.0))
    pols = app_data["policies"]
    s = Session([pols / "tiny_mlp", pols / "tiny_sp_g2", pols / "tiny_sp"], [eps])
    assert s.policy_names()[0] == "tiny_mlp"  # the first one listed is a control without attention
    assert defaults.pick_policy(s) == "tiny_sp_g2"  # the first with StereoPatch fusion and an ACT head
    eid, t = defaults.pick_episode(s)
    assert eid.endswith("a_never") and t == 0
    px = defaults.grasp_pixel(s, [e for e in s.episode_ids() if e.endswith("b_grasp")][0])
    # camera looking straight down from (0, 0, 1), f = 110, c = ((W-1)/2, (H-1)/2): the world point
    # (0.02, -0.01, 0) is at camera (0.02, 0.01, 1)
    from app_toys import H, W

    assert px == pytest.approx((110 * 0.02 + (W - 1) / 2, 110 * 0.01 + (H - 1) / 2))
    assert defaults.cell_centre((1, 2), (4, 8), (H, W)) == pytest.approx((2.5 * W / 8 - 0.5, 1.5 * H / 4 - 0.5))


def test_a_switch_carries_the_pixel_over_or_resets_visibly():
    carry = defaults.carry_selection
    none = lambda: None  # noqa: E731
    # same image, another grid: the same pixel, that grid's cell, and the note says so
    assert carry((100.0, 10.0), (0, 6), "clicked", (4, 8), (2, 4), (64, 128), (64, 128), none) == \
        ((0, 3), (100.0, 10.0), "carried over from the 4x8 grid (same pixel)")
    # same grid: unchanged, the note kept
    assert carry((100.0, 10.0), (0, 6), "clicked", (4, 8), (4, 8), (64, 128), (64, 128), none) == \
        ((0, 6), (100.0, 10.0), "clicked")
    # another image size: reset to the new episode's default (its grasp pixel), saying why
    cell, px, note = carry((100.0, 10.0), (0, 6), "clicked", (4, 8), (10, 20), (64, 128), (160, 320),
                           lambda: (140.0, 56.0))
    assert cell == (3, 8) and px == (140.0, 56.0) and note == "selection reset (image size 320x160 differs from 128x64)"
    # no default pixel: the grid's centre, its pixel
    cell, px, note = carry(None, None, "", None, (4, 8), None, (64, 128), none)
    assert cell == (2, 4) and px == pytest.approx((71.5, 39.5)) and note == "selection reset (nothing was selected)"
    # a policy without a grid: no selection, and the label says so
    assert carry((1.0, 1.0), (0, 0), "", (4, 8), None, (64, 128), (64, 128), none, "ctrl") == \
        (None, None, "selection cleared: ctrl has no patch grid")


# -- clicks on GUI pictures -----------------------------------------------------------------------

def test_relayed_clicks_map_back_to_image_pixels():
    p = relay.Pick.parse("Reference RGB|101.00|41.00|256|128|1766")
    assert p == relay.Pick("Reference RGB", 101.0, 41.0, 256, 128)
    assert relay.Pick.parse("nonsense") is None and relay.Pick.parse("a|b|c|d|e") is None
    # the picture shows the image at scale 2: picture pixel (2u + 1, 2v + 1) is image pixel (u, v)
    assert relay.image_pixel(2 * 50 + 1, 2 * 20 + 1, (0, 0), 2, (64, 128)) == pytest.approx((50.0, 20.0))
    assert relay.image_pixel(10, 18 + 3, (0, 18), 2, (64, 128)) == pytest.approx((4.5, 1.0))
    assert relay.image_pixel(2 * 128 + 5, 10, (0, 0), 2, (64, 128)) is None  # on the colour bar
    js = relay.script("uuid-1", ["b", "a"])
    assert '"uuid-1"' in js and '["a", "b"]' in js and "plotly_click" in js


# -- colour bars ----------------------------------------------------------------------------------

def test_every_map_picture_carries_a_colour_bar_and_the_detector_tells():
    rng = np.random.default_rng(0)
    maps = rng.random((8, 10, 20))
    shared = imaging.mosaic(maps, [f"m{i}" for i in range(8)], cell_px=8, cols=4, unit="attention weight",
                            shared_scale=True)
    own = imaging.mosaic(maps, [f"m{i}" for i in range(8)], cell_px=8, cols=4, unit="attention weight")
    fixed = imaging.mosaic(maps, [f"m{i}" for i in range(8)], cell_px=8, cols=4, unit="w", vrange=(0.0, 1.0))
    bare = imaging.mosaic(maps, [f"m{i}" for i in range(8)], cell_px=8, cols=4)
    assert colorbar_strips(shared) and colorbar_strips(own) and colorbar_strips(fixed)
    assert colorbar_strips(bare) == []  # a map without a bar is caught
    photo = rng.integers(0, 256, (160, 320, 3)).astype(np.uint8)
    assert colorbar_strips(photo) == []
    assert colorbar_strips(imaging.with_colorbar(photo, 0.85, 1.2, "turbo", "depth (m)"))
    smooth = imaging.colormap(np.repeat(np.linspace(0, 1, 160)[:, None], 320, 1), 0, 1)
    assert colorbar_strips(smooth) == []  # a smooth map is not a bar


def test_shared_scale_is_one_range_for_every_tile():
    m = np.stack([np.full((4, 8), 0.1), np.full((4, 8), 0.4)])
    pic = imaging.mosaic(m, ["a", "b"], cell_px=10, cols=2, shared_scale=True, unit="w")
    own = imaging.mosaic(m, ["a", "b"], cell_px=10, cols=2, unit="w")
    # shared: the two constant tiles get different colours (0.1 and 0.4 of one scale); own: each is its max
    y = 6 + imaging.mosaic_label_band() + 5
    bar = max(imaging.colorbar_width(0.0, hi, ticks=3) for hi in (0.1, 0.4)) + 2  # own: a bar beside every tile
    assert not np.array_equal(pic[y, 6 + 5], pic[y, 6 + 80 + 6 + 5])
    assert np.array_equal(own[y, 6 + 5], own[y, 6 + 80 + bar + 6 + 5])
    assert not np.array_equal(own[y, 6 + 5], (255, 255, 255))


# -- plots ----------------------------------------------------------------------------------------

def test_chunk_figure_axes_units_integer_steps_legend_outside_and_one_metre_scale():
    base = np.stack([np.linspace(0, 0.10, 10), np.full(10, 0.02), np.linspace(0.2, 0.15, 10), np.zeros(10)], 1)
    swapped = base + np.array([0.005, 0.005, 0.0, 0.0])
    fig = plots.chunk_figure("t", "swap_chunks", {"base": base, "swapped": swapped}, {}, ["x", "y", "z", "gripper"],
                             "robot", k=5)
    doc = json.loads(fig.to_json())
    lay = doc["layout"]
    ys = [lay[f"yaxis{'' if i == 0 else i + 1}"] for i in range(4)]
    xs = [lay[f"xaxis{'' if i == 0 else i + 1}"] for i in range(4)]
    assert [y["title"]["text"] for y in ys] == ["m", "m", "m", "0 open .. 1 closed"]
    assert all(x["dtick"] == 1 and x["tickformat"] == "d" for x in xs)  # integer action steps
    assert xs[-1]["title"]["text"] == "action step in the chunk"
    spans = [y["range"][1] - y["range"][0] for y in ys[:3]]
    assert spans == pytest.approx([spans[0]] * 3)  # x, y, z at one scale: 5 mm looks like 5 mm
    assert spans[0] == pytest.approx(0.105 * 1.12, rel=1e-6)
    # the legend sits above the top subplot (container coordinates above the plot area's top margin)
    assert lay["legend"]["yref"] == "container" and lay["legend"]["yanchor"] == "top"
    assert (1 - lay["legend"]["y"]) * lay["height"] < lay["margin"]["t"]
    assert len(doc["data"]) == 8 and sum(t["showlegend"] for t in doc["data"]) == 2
    assert [s for s in lay["shapes"] if s["type"] == "rect"]  # the k leading actions shaded


def test_timeline_figure_gaps_for_frames_not_computed_and_marks():
    demo = np.zeros((6, 4))
    pred = np.full((6, 4), np.nan)
    pred[2] = 0.01
    fig = plots.episode_timeline(6, ["x", "y", "z", "gripper"], demo, pred, {"gripper opening (m)": np.ones(6)},
                                 {"gripper closes": 4}, 3, policy="p")
    doc = json.loads(fig.to_json())  # valid JSON: NaN became null
    assert doc["layout"]["meta"] == "timeline"
    pr = [t for t in doc["data"] if t["name"].startswith("predicted")][0]
    assert pr["y"] == [None, None, 0.01, None, None, None]
    xs = [line["x0"] for line in doc["layout"]["shapes"]]
    assert 4.0 in xs and 3.0 in xs  # the milestone and the current frame
    assert doc["layout"]["yaxis5"]["title"]["text"] == "m"  # the opening in metres
    dd = np.full(6, np.nan)
    dd[1] = 0.3
    two = json.loads(plots.episode_timeline(6, ["x"], demo[:, :1], None, {"swap deltas (robot units)":
                                            {"d_depth": dd, "d_rgb": dd / 10}}, {}, 0).to_json())
    assert [t["name"] for t in two["data"]] == ["demonstrated", "d_depth", "d_rgb"]
    assert two["data"][2]["y"][1] == pytest.approx(0.03) and two["layout"]["yaxis2"]["title"]["text"] == "robot units"


def test_the_timeline_shows_the_swaps_computed_for_this_episode(app_data):
    from workbench.session import Session

    # a session of its own: the shared one may already hold swaps other tests computed
    session = Session(sorted(app_data["policies"].iterdir()), [app_data["stack"]], data_roots=[app_data["root"]])
    eids = session.episode_ids()
    assert session.cached_swap_deltas("tiny_sp", eids[0]) == {}
    out = session.swap("tiny_sp", (eids[0], 2), (eids[1], 0), k=3, units="raw")
    got = session.cached_swap_deltas("tiny_sp", eids[0])
    assert got == {2: (pytest.approx(out["result"].d_depth), pytest.approx(out["result"].d_rgb), "raw")}
    assert session.cached_swap_deltas("tiny_sp", eids[1]) == {}  # the donor's episode is not the base
    assert session.cached_swap_deltas("tiny_sp_g2", eids[0]) == {}


def test_study_figure_one_legend_entry_per_variant_and_the_intervals_of_the_report():
    def split(k: int, n: int, lo: float, hi: float) -> dict:
        return {"successes": k, "episodes": n, "rate": k / n, "ci95": [lo, hi]}

    groups = [{"variant": v, "head": "act", "coverage": {"n_anchors": 9, "demos_per_anchor": d, "demos": 9 * d,
                                                          "label": f"9x{d}"},
               "splits": {"seen": split(8, 10, 0.49, 0.94), "heldout": split(3, 10, 0.11, 0.6)}}
              for v in ("stereopatch", "appearance") for d in (2, 5)]
    doc = json.loads(plots.study_figure({"name": "s", "task": "pick_place", "groups": groups}).to_json())
    lay = doc["layout"]
    assert lay["meta"] == plots.STUDY_META and lay["legend"]["font"]["size"] >= 11
    shown = [t["name"] for t in doc["data"] if t.get("showlegend")]
    assert shown == ["stereopatch", "appearance"]  # one entry per variant (its lines and bars toggle together)
    lines = [t for t in doc["data"] if t["type"] == "scatter"]
    bars = [t for t in doc["data"] if t["type"] == "bar"]
    assert len(lines) == 4 and len(bars) == 4 and all(t["legendgroup"] == t["name"] for t in doc["data"])
    held = next(t for t in lines if t["name"] == "stereopatch" and t["line"]["dash"] == "solid")
    assert held["y"] == [0.3, 0.3]
    assert held["error_y"]["array"] == pytest.approx([0.3, 0.3]) and held["error_y"]["arrayminus"] == pytest.approx([0.19, 0.19])
    assert "3/10 = 0.30 (95% CI 0.11-0.60)" in held["hovertext"][0]
    assert bars[0]["x"] == ["coverage 9x2", "coverage 9x5"] and "text" not in bars[0]  # nothing written on the bars
    assert lay["xaxis2"].get("matches") is None and lay["xaxis2"]["type"] == "category"
