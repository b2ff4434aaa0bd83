"""LeRobot export that LeRobot's own readers accept: no stream with B-frames (every frame found by
the seek-then-decode random access LeRobot's decoders do), the depth profiles (native 12-bit
lossless; lerobot-0.4: an RGB video with (3, 1, 1) stats, what LeRobot 0.4.x validates), and
``source/episode`` ids that name no folder of the exporting machine. Tiny written episodes."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

av = pytest.importorskip("av")
pq = pytest.importorskip("pyarrow.parquet")

from stereopatch.data.cli import export_episodes, import_episodes  # noqa: E402
from stereopatch.data.exporters import ExportError, export_lerobot  # noqa: E402
from stereopatch.data.importers import import_dataset  # noqa: E402
from stereopatch.data.importers.lerobot import dequantize_depth, quantize_depth  # noqa: E402
from stereopatch.data.store import EpisodeMeta, EpisodeWriter, open_episode  # noqa: E402

H, W, FPS = 24, 32, 20
LENGTHS = (13, 9)  # odd lengths: the second episode's frames start on an odd frame of each file
TOLERANCE_S = 1e-4  # LeRobot's default tolerance_s
LOG_LO, LOG_HI = np.log(0.01 + 3.5), np.log(10.0 + 3.5)  # the default quantiser: d_min 0.01, d_max 10, shift 3.5 m


def _codes8(d):
    """The 8-bit codes of the default log quantiser, from its formula (invalid depth: code 0)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.rint((np.log(d.astype(np.float64) + 3.5) - LOG_LO) / (LOG_HI - LOG_LO) * 255)
    return np.nan_to_num(q, nan=0.0).clip(0, 255).astype(np.int16)


def _frames(n: int, seed: int):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = rng.uniform(0.4, 1.2, (H, W)).astype(np.float32)
    for t in range(n):  # moving gradients: every frame differs from its neighbours
        rgb = np.stack([(xx * 8 + t * 9) % 256, (yy * 10 + t * 5) % 256, (xx + yy + t * 17) % 256], -1)
        depth = (0.6 + 0.3 * np.sin((xx + 2 * t) / 5.0) * np.cos(yy / 7.0) + 0.05 * base).astype(np.float32)
        depth[0, :3] = 0.0  # invalid pixels, as a stereo matcher leaves them
        yield {"rgb": rgb.astype(np.uint8), "depth": depth,
               "state": np.array([t, -t, 0.5 * t, 0.04], np.float32) + seed,
               "action": np.array([0.1 * t, 0.0, -0.1, 1.0], np.float32)}


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("src") / "demos"
    for i, n in enumerate(LENGTHS):
        with EpisodeWriter(root / f"ep_{i:04d}", EpisodeMeta(fps=FPS, task="push"), fsync=False) as w:
            for fr in _frames(n, i):
                w.append(fr)
            w.close({"success": bool(i % 2), "failure_class": None if i % 2 else "timeout"})
    return root


def _streams(out):
    return sorted((out / "videos").glob("*/chunk-*/file-*.mp4"))


def _sequential(path, fmt):
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        return {int(fr.pts): fr.to_ndarray(format=fmt) for fr in c.decode(st)}


def _seek_decode(path, ts, fmt, lerobot_06: bool):
    """The frame nearest ``ts`` as LeRobot's PyAV paths find it: seek back to the key frame at or
    before the query (0.6: one tick early on the stream; 0.4's torchvision VideoReader: the query
    truncated to ticks), decode forward until a frame at or past it."""
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        target = round(ts / st.time_base) - 1 if lerobot_06 else int(ts / st.time_base)
        c.seek(max(0, target), backward=True, any_frame=False, stream=st)
        loaded = []
        for fr in c.decode(st):
            if fr.pts is None:
                continue
            loaded.append((float(fr.pts * st.time_base), int(fr.pts), fr.to_ndarray(format=fmt)))
            if loaded[-1][0] >= ts:
                break
    return min(loaded, key=lambda x: abs(x[0] - ts))


@pytest.mark.parametrize("rgb_codec,depth_profile", [("av1", "native"), ("h264", "lerobot-0.4"),
                                                     ("hevc", "native")])
def test_no_stream_has_b_frames_and_every_frame_is_found_in_random_order(episodes, tmp_path, rgb_codec,
                                                                          depth_profile):
    out = tmp_path / "ds"
    export_lerobot([episodes], out, rgb_codec=rgb_codec, depth_profile=depth_profile)
    info = json.loads((out / "meta" / "info.json").read_text())
    streams = _streams(out)
    assert {p.parts[-3] for p in streams} == {"observation.images.rgb", "observation.images.depth"}
    total = sum(LENGTHS)
    for path in streams:
        depth12 = info["features"][path.parts[-3]]["info"]["video.pix_fmt"] == "gray12le"
        fmt = "gray12le" if depth12 else "rgb24"
        with av.open(str(path)) as c:
            st = c.streams.video[0]
            tb = st.time_base
            assert not st.codec_context.has_b_frames, path
            packets = [p for p in c.demux(st) if p.size]
        assert len(packets) == total
        assert all(p.pts == p.dts for p in packets), (path, [(p.pts, p.dts) for p in packets[:4]])  # no reordering
        with av.open(str(path)) as c:
            kinds = {int(fr.pict_type) for fr in c.decode(c.streams.video[0])}
        assert int(av.video.frame.PictureType.B) not in kinds, (path, kinds)
        seq = _sequential(path, fmt)
        order = list(range(total))
        random.Random(7).shuffle(order)
        assert sorted(seq) == [round(i / FPS / tb) for i in range(total)]
        for i in order:
            for lerobot_06 in (True, False):
                t, pts, img = _seek_decode(path, i / FPS, fmt, lerobot_06)
                assert abs(t - i / FPS) < TOLERANCE_S, (path.parts[-3], i, t)
                np.testing.assert_array_equal(img, seq[pts], err_msg=f"{path.parts[-3]} frame {i}")


def test_native_profile_keeps_every_depth_code_through_the_round_trip(episodes, tmp_path):
    out = tmp_path / "ds"
    export_lerobot([episodes], out, depth_profile="native")
    f = json.loads((out / "meta" / "info.json").read_text())["features"]["observation.images.depth"]
    assert f["shape"] == [H, W, 1] and f["info"]["is_depth_map"] is True
    assert f["info"]["video.extra_options"] == {"x265-params": "lossless=1:bframes=0"}
    src = [open_episode(p) for p in sorted(episodes.iterdir())]
    back = [open_episode(p) for p in import_dataset("lerobot", out, tmp_path / "back")]
    for a, b in zip(src, back):
        codes = quantize_depth(a.array("depth"))
        np.testing.assert_array_equal(quantize_depth(b.array("depth")), codes)  # every code identical
        np.testing.assert_array_equal(b.array("depth"), dequantize_depth(codes))
        assert "depth_note" not in b.manifest["source"]


def test_lerobot_04_profile_is_an_rgb_video_with_stats_lerobot_04_accepts(episodes, tmp_path, capsys):
    out = tmp_path / "ds"
    assert export_episodes([episodes], out, depth_profile="lerobot-0.4", progress=False) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["depth_profile"] == "lerobot-0.4"
    info = json.loads((out / "meta" / "info.json").read_text())
    f = info["features"]["observation.images.depth"]
    assert (f["dtype"], f["shape"], f["names"]) == ("video", [H, W, 3], ["height", "width", "channels"])
    fi = f["info"]
    assert fi["is_depth_map"] is False and "depth_unit" not in fi  # an image to LeRobot, not a depth map
    assert (fi["video.channels"], fi["video.pix_fmt"], fi["video.codec"]) == (3, "yuv444p10le", "hevc")
    rec = fi["stereopatch.depth_image"]
    assert (rec["bits"], rec["depth_min"], rec["depth_max"], rec["shift"]) == (8, 0.01, 10.0, 3.5)

    # LeRobot 0.4.4's stats check: every stat of an "image" feature (3, 1, 1), count (1,)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    rows = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    per_episode = [{k: {s: r[f"stats/{k}/{s}"] for s in stats[k]} for k in stats} for r in rows]
    for where in [stats, *per_episode]:  # meta/stats.json and each episode's (aggregate_datasets)
        for key in ("observation.images.rgb", "observation.images.depth"):
            for s, v in where[key].items():
                assert np.asarray(v).shape == ((1,) if s == "count" else (3, 1, 1)), (key, s)

    # the video: R = G = B = the 8-bit codes of the quantiser, exactly (lossless, 256 levels in 10-bit luma)
    src = [open_episode(p) for p in sorted(episodes.iterdir())]
    depth = np.concatenate([e.array("depth") for e in src])
    codes = _codes8(depth)
    vid = np.stack(list(_sequential(out / "videos" / "observation.images.depth" / "chunk-000" / "file-000.mp4",
                                    "rgb24").values())).astype(np.int16)
    assert vid.shape == (len(depth), H, W, 3)
    np.testing.assert_array_equal(vid[..., 0], vid[..., 2])
    np.testing.assert_array_equal(vid[..., 0], codes)
    s = stats["observation.images.depth"]  # stats of what LeRobot decodes: codes / 255, per channel
    assert np.allclose(np.asarray(s["mean"]).ravel(), codes.mean() / 255, rtol=1e-6)
    assert np.allclose(np.asarray(s["max"]).ravel(), codes.max() / 255) and 0 <= np.min(s["min"])

    # our importer reads it back as depth, lossy and said so (manifest and a one-line note on import)
    assert import_episodes("lerobot", out, tmp_path / "back") == 0
    assert "lerobot-0.4 export profile" in capsys.readouterr().err
    for a, p in zip(src, sorted((tmp_path / "back").iterdir())):
        b = open_episode(p)
        assert "lossy" in b.manifest["source"]["depth_note"]
        da, db = a.array("depth"), b.array("depth")
        ok = da > 0.01
        bound = (da[ok] + 3.5) * np.expm1(0.5 * (LOG_HI - LOG_LO) / 255)  # half a code (in log space)
        assert (np.abs(db[ok] - da[ok]) <= bound + 1e-6).all()
        np.testing.assert_array_equal(b.array("state"), a.array("state"))


def test_source_episode_is_an_id_not_an_absolute_path(episodes, tmp_path):
    out = tmp_path / "ds"
    export_lerobot([episodes, episodes / "ep_0001"], out, depth_profile="none")
    rows = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    ids = [r["source/episode"] for r in rows]
    assert ids == ["demos/ep_0000", "demos/ep_0001", "ep_0001"]
    assert not any(str(tmp_path.parent) in i or i.startswith("/") for i in ids)


def test_depth_profile_none_and_unknown(episodes, tmp_path):
    s = export_lerobot([episodes], tmp_path / "a", depth_profile="none")
    assert s["skipped_keys"] == {"depth": "--depth-profile none"} and s["depth_profile"] is None
    assert "observation.images.depth" not in json.loads((tmp_path / "a" / "meta" / "info.json").read_text())["features"]
    with pytest.raises(ExportError, match="unknown depth profile 'lerobot-0.3'"):
        export_lerobot([episodes], tmp_path / "b", depth_profile="lerobot-0.3")
    assert not (tmp_path / "b").exists()


def test_a_damaged_depth_image_record_is_refused_by_name(episodes, tmp_path):
    from stereopatch.data.importers.common import ImportFormatError

    out = tmp_path / "ds"
    export_lerobot([episodes], out, depth_profile="lerobot-0.4", rgb_codec="h264")
    info_path = out / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.images.depth"]["info"]["stereopatch.depth_image"]["bits"] = 12
    info_path.write_text(json.dumps(info))
    with pytest.raises(ImportFormatError, match="integer bits 1..8") as e:
        import_dataset("lerobot", out, tmp_path / "back")
    assert "features.observation.images.depth.info.stereopatch.depth_image" in str(e.value)
    assert str(info_path) in str(e.value)
