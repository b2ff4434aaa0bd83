"""Depth sources: rendered pass-through, StereoSGBM against rendered depth, the ONNX adapter."""

from __future__ import annotations

import numpy as np
import pytest

from stereopatch.data.depth import OnnxStereoDepth, RenderedDepth, StereoPair, StereoSGBMDepth, disparity_to_depth, make_depth_source
from stereopatch.envs import make_env


@pytest.fixture(scope="module")
def frames():
    out = []
    for task in ("stack_extract", "pick_place"):
        env = make_env(task)
        try:
            obs = env.reset(4)
            seg = env.render_segmentation("left")
            out.append((task, obs, (seg >= 0) & (seg != env.model.geom("table").id)))
        finally:
            env.close()
    return out


def test_sgbm_matches_rendered_depth_on_objects(frames):
    src = StereoSGBMDepth()
    for task, obs, objects in frames:
        d = src.compute(obs)
        assert d.shape == obs.depth.shape and d.dtype == np.float32
        ok = objects & (d > 0)
        assert ok.sum() > 0.7 * objects.sum(), task
        err = np.median(np.abs(d[ok] - obs.depth[ok]))
        assert err < 0.02, f"{task}: median SGBM error on objects {err * 1000:.1f} mm"
        # the left strip the right camera cannot see stays invalid
        assert (d[:, :5] == 0).all()


def test_sgbm_accepts_a_bare_pair_and_checks_it(frames):
    _, obs, _ = frames[0]
    pair = StereoPair(obs.rgb, obs.rgb_right, obs.camera.K, obs.extras["stereo_baseline"], obs.extras["depth_range"])
    src = make_depth_source("sgbm")
    assert np.array_equal(src.compute(pair), src.compute(obs))
    with pytest.raises(ValueError, match="rgb_right"):
        src.compute(obs.replace(rgb_right=None))
    with pytest.raises(ValueError, match="baseline"):
        src.compute(obs.replace(extras={}))
    with pytest.raises(ValueError, match="multiple of 16"):
        StereoSGBMDepth(num_disparities=50)


def test_rendered_depth_passthrough(frames):
    _, obs, _ = frames[0]
    d = obs.depth.copy()
    d[0, 0], d[0, 1] = np.nan, -1.0
    out = RenderedDepth().compute(obs.replace(depth=d))
    assert out[0, 0] == 0 and out[0, 1] == 0 and np.array_equal(out[1:], obs.depth[1:])
    with pytest.raises(TypeError):
        RenderedDepth().compute(StereoPair(obs.rgb, obs.rgb_right, obs.camera.K, 0.1))


def test_disparity_to_depth():
    d = disparity_to_depth(np.array([[10.0, 0.0, -1.0, np.inf]]), fx=500.0, baseline=0.1)
    assert np.allclose(d, [[5.0, 0.0, 0.0, 0.0]])


class _FakeSession:
    """Stands in for onnxruntime.InferenceSession: a constant disparity at half resolution."""

    class _Arg:
        def __init__(self, name):
            self.name = name

    def __init__(self, value):
        self.value = value
        self.feeds = None

    def get_inputs(self):
        return [self._Arg("left"), self._Arg("right")]

    def get_outputs(self):
        return [self._Arg("disparity")]

    def run(self, names, feeds):
        self.feeds = feeds
        _, _, h, w = feeds["left"].shape
        return [np.full((1, 1, h, w), self.value, np.float32)]


def test_onnx_adapter_interface(frames):
    _, obs, _ = frames[0]
    sess = _FakeSession(8.0)
    src = OnnxStereoDepth(session=sess, input_size=(80, 160))
    d = src.compute(obs)
    assert sess.feeds["left"].shape == (1, 3, 80, 160) and sess.feeds["left"].dtype == np.float32
    # disparity at half width is scaled back by 2 before depth = fx * b / d
    want = obs.camera.K[0, 0] * obs.extras["stereo_baseline"] / 16.0
    assert d.shape == obs.depth.shape and np.allclose(d, want)


def test_onnx_adapter_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        OnnxStereoDepth(tmp_path / "missing.onnx")
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        f = tmp_path / "net.onnx"
        f.write_bytes(b"not a model")
        with pytest.raises(ImportError, match="pip install onnxruntime"):
            OnnxStereoDepth(f)
    with pytest.raises(KeyError, match="known"):
        make_depth_source("lidar")
