"""A real ONNX stereo network behind OnnxStereoDepth: a small cost-volume network (stereo_toys.py)
exported with torch.onnx, run with onnxruntime on a stereo pair our simulator renders, checked
against the same network in torch and against the rendered depth; then ``onnx:PATH`` as the
depth source of collect, workbench rollout and the workbench's rollout service."""

from __future__ import annotations

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")
torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")

from stereo_toys import CostVolumeStereo, export_onnx  # noqa: E402

from stereopatch.data.store import open_episode  # noqa: E402
from stereopatch.data.depth import DepthSourceEnv, OnnxStereoDepth, StereoPair, disparity_to_depth, make_depth_source
from stereopatch.envs import make_env  # noqa: E402
from stereopatch.envs.collect import collect_episodes  # noqa: E402

MIN_D, MAX_D = 48, 72  # the compact scene's disparities: fx * 0.1 m / (0.9 .. 1.2 m) = 54 .. 72 px
BASELINE = 0.1


@pytest.fixture(scope="module")
def net_onnx(tmp_path_factory):
    net = CostVolumeStereo(MIN_D, MAX_D).eval()
    return net, export_onnx(net, tmp_path_factory.mktemp("onnx") / "stereo.onnx")


@pytest.fixture(scope="module")
def obs():
    env = make_env("stack_extract")
    try:
        o = env.reset(3)
        for _ in range(4):  # bring the gripper into view, above the blocks
            o, _info = env.step(np.array([0.0, 0.0, 0.15, 0.0], np.float32))
        return o
    finally:
        env.close()


def _torch_disparity(net, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    def t(img):
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()

    with torch.no_grad():
        return net(t(left), t(right))[0, 0].numpy()


def test_the_exported_graph_has_the_adapters_layout(net_onnx):
    _, path = net_onnx
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ins, outs = sess.get_inputs(), sess.get_outputs()
    assert [i.name for i in ins] == ["left", "right"] and [o.name for o in outs] == ["disparity"]
    assert ins[0].shape[:2] == [1, 3] and isinstance(ins[0].shape[2], str)  # dynamic height and width
    assert outs[0].shape[:2] == [1, 1]


def test_adapter_matches_the_torch_network_and_finds_the_rendered_depth(net_onnx, obs):
    net, path = net_onnx
    src = make_depth_source(f"onnx:{path}")
    assert isinstance(src, OnnxStereoDepth)
    depth = src.compute(obs)
    assert depth.shape == obs.depth.shape and depth.dtype == np.float32
    ref = disparity_to_depth(_torch_disparity(net, obs.rgb, obs.rgb_right), float(obs.camera.K[0, 0]), BASELINE)
    np.testing.assert_allclose(depth, ref, rtol=1e-4, atol=1e-5)
    # block matching on random features: within about one pixel of disparity (~2 cm at 1.2 m)
    ok = obs.depth > 0
    ok[:, :MAX_D] = False  # the right camera does not see the left image's first columns
    err = np.abs(depth - obs.depth)[ok]
    assert np.median(err) < 0.012 and np.mean(err < 0.025) > 0.8, (np.median(err), np.mean(err < 0.025))


def test_fixed_input_size_resizes_the_pair_and_scales_the_disparity(net_onnx, obs):
    net, path = net_onnx
    H, W = obs.rgb.shape[:2]
    src = OnnxStereoDepth(path, input_size=(H // 2, W // 2))
    small = [cv2.resize(im, (W // 2, H // 2), interpolation=cv2.INTER_AREA) for im in (obs.rgb, obs.rgb_right)]
    disp = cv2.resize(_torch_disparity(net, *small), (W, H), interpolation=cv2.INTER_NEAREST) * (W / (W // 2))
    want = disparity_to_depth(disp, float(obs.camera.K[0, 0]), BASELINE)
    np.testing.assert_allclose(src.compute(obs), want, rtol=1e-4, atol=1e-5)
    pair = StereoPair(obs.rgb, obs.rgb_right, obs.camera.K, BASELINE)
    np.testing.assert_allclose(src.compute(pair), want, rtol=1e-4, atol=1e-5)


def test_collect_stores_the_networks_depth(net_onnx, tmp_path):
    _, path = net_onnx
    collect_episodes("stack_extract", 1, tmp_path / "eps", seed=2, depth=f"onnx:{path}", progress=False,
                     fsync=False, env_kwargs={"max_steps": 3})
    ep = open_episode(tmp_path / "eps" / "episode_000000")
    src = OnnxStereoDepth(path)
    assert ep.manifest["source"]["depth_source"] == f"onnx:{path}"
    for t in range(len(ep)):
        f = ep.frame(t)
        np.testing.assert_array_equal(f["depth"], src.compute(StereoPair(f["rgb"], f["rgb_right"], ep.camera.K, BASELINE)))


def _check_recorded(folder, path):
    (ep_dir,) = [p for p in folder.iterdir() if p.is_dir()]
    ep = open_episode(ep_dir)
    assert len(ep) >= 2
    src = OnnxStereoDepth(path)
    for t in range(len(ep)):
        f = ep.frame(t)
        d = src.compute(StereoPair(f["rgb"], f["rgb_right"], ep.camera.K, BASELINE))
        np.testing.assert_array_equal(f["depth"], d)
        assert not np.array_equal(f["depth"], np.zeros_like(d))


def test_workbench_rollout_with_an_onnx_depth_source(net_onnx, tmp_path):
    from workbench.rollout.cli import rollout

    _, path = net_onnx
    assert rollout("expert", env="sim:stack_extract", episodes=1, max_steps=3, rate=0, record=str(tmp_path / "rec"),
                   depth_source=f"onnx:{path}", quiet=True) == 0
    _check_recorded(tmp_path / "rec", path)
    with pytest.raises(SystemExit, match="stereo network file"):
        rollout("expert", env="sim:stack_extract", episodes=1, max_steps=2, rate=0,
                depth_source=f"onnx:{tmp_path / 'missing.onnx'}", quiet=True)


def test_the_workbench_rollout_service_uses_the_serve_depth_source(net_onnx, tmp_path):
    from workbench.rollout.service import RolloutService

    _, path = net_onnx
    svc = RolloutService(policy_path=lambda name: tmp_path, register=lambda folder: [], record_root=tmp_path / "rec")
    svc.depth_source = f"onnx:{path}"  # what `workbench serve --depth-source onnx:PATH` sets
    try:
        st = svc.start(env="sim:stack_extract", policy="expert", episodes=1, max_steps=3, rate=0)
        assert svc.config["depth_source"] == f"onnx:{path}" and st is not None
        assert svc.runner.wait(120)
        svc._watcher.join(30)
    finally:
        svc.close()
    _check_recorded(tmp_path / "rec", path)


def test_serve_refuses_a_missing_network_at_startup(tmp_path, capsys):
    from workbench.server import serve

    assert serve(depth_source=f"onnx:{tmp_path / 'none.onnx'}", warm=False, quiet=True) == 2
    assert "stereo network file" in capsys.readouterr().err
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert serve(depth_source=f"onnx:{bad}", warm=False, quiet=True) == 2
    assert "onnxruntime cannot load" in capsys.readouterr().err
    assert serve(depth_source="nonsense", warm=False, quiet=True) == 2
    assert "unknown depth source" in capsys.readouterr().err


def test_depth_source_env_forwards_everything_else(net_onnx):
    _, path = net_onnx
    env = make_env("stack_extract")
    wrapped = DepthSourceEnv(env, OnnxStereoDepth(path))
    with wrapped:
        o = wrapped.reset(1)
        assert o.extras["depth_source"] == "onnx" and wrapped.spec is env.spec
        o2, info = wrapped.step(np.array([0.0, 0.0, 0.2, 0.0], np.float32))
        assert info is env.info
        np.testing.assert_array_equal(o2.depth, wrapped.depth_source.compute(o2))
        rendered = env._observe().depth  # the same state, the simulator's own depth
        assert not np.array_equal(o2.depth, rendered) and np.median(np.abs(o2.depth - rendered)[:, MAX_D:]) < 0.02
