"""robomimic calibration and depth: a dataset written as robomimic's dataset_states_to_obs.py --depth
writes it, from views our MuJoCo renders, imports calibrated with metric depth; the eye-in-hand
matrix robomimic stores is reported as not a pose and never used."""

from __future__ import annotations

import json

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from robomimic_fixture import CAMERAS, H, W, render_scene, write_robomimic  # noqa: E402

from stereopatch.core import geometry as G  # noqa: E402
from stereopatch.data.cli import episodes_info, import_episodes  # noqa: E402
from stereopatch.data.importers import ImportFormatError, import_dataset  # noqa: E402
from stereopatch.data.importers.robomimic import EYE_IN_HAND_WHY  # noqa: E402
from stereopatch.data.store import open_episode  # noqa: E402
from stereopatch.data.pointcloud import observation_points  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    return render_scene()


@pytest.fixture(scope="module")
def imported(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("rm")
    src = write_robomimic(root / "lift_depth.hdf5", scene)
    return scene, import_dataset("robomimic", src, root / "native")


def test_agentview_is_calibrated_with_robomimic_matrices_in_our_convention(imported):
    scene, paths = imported
    ep = open_episode(paths[0])
    info = scene["camera_info"]["agentview"]
    cam = ep.camera
    assert cam is not None and (cam.width, cam.height) == (W, H)
    # robomimic's principal point (W/2, H/2) is the centre of an image spanning [0, W]; ours
    # puts pixel centres on integers, so the same centre is ((W - 1)/2, (H - 1)/2)
    np.testing.assert_allclose(cam.K[:2, 2], [(W - 1) / 2, (H - 1) / 2])
    np.testing.assert_allclose(cam.K[[0, 1], [0, 1]], np.asarray(info["intrinsics"])[[0, 1], [0, 1]])
    np.testing.assert_allclose(cam.T_world_from_cam, info["extrinsics"])
    assert ep.cameras["wrist"] is None
    src = ep.manifest["source"]
    assert src["calibration"] == "robomimic camera_info"
    rep = src["camera_report"]
    assert rep["agentview"]["status"] == "pose" and rep["agentview"]["native_key"] == "rgb"
    assert rep["robot0_eye_in_hand"]["status"] == "not_a_pose"
    assert rep["robot0_eye_in_hand"]["why"] == EYE_IN_HAND_WHY and rep["robot0_eye_in_hand"]["native_key"] == "wrist"


def test_depth_is_imported_as_metres_with_its_provenance(imported):
    scene, paths = imported
    ep = open_episode(paths[1])
    assert "depth" in ep.keys and "obs.agentview_depth" not in ep.keys
    assert "obs.robot0_eye_in_hand_depth" in ep.keys  # the wrist depth stays an extra array
    for t in range(len(ep)):
        np.testing.assert_array_equal(ep.frame(t)["depth"], scene["depth"]["agentview"][t][..., 0])
        np.testing.assert_array_equal(ep.frame(t)["rgb"], scene["rgb"]["agentview"][t])
        np.testing.assert_array_equal(ep.frame(t)["wrist"], scene["rgb"]["robot0_eye_in_hand"][t])
    units = ep.manifest["source"]["depth_units"]
    assert units["unit"] == "m" and units["key"] == "obs/agentview_depth"
    assert "get_real_depth_map" in units["basis"]
    assert ep.outcome["success"] is False and open_episode(paths[0]).outcome["success"] is True


def test_backprojected_table_pixels_land_on_the_table_plane(imported):
    scene, paths = imported
    ep = open_episode(paths[0])
    obs = ep.observation(0)
    pts, ok = G.backproject(obs.depth, obs.camera)
    mask = scene["table_mask"] & ok
    assert mask.sum() > 0.3 * H * W  # the table fills much of the agent view
    z = pts[mask][:, 2]
    assert np.abs(z - scene["table_top"]).max() < 2e-3, np.abs(z - scene["table_top"]).max()
    assert np.abs(np.median(z) - scene["table_top"]) < 3e-4
    xy = pts[mask][:, :2]
    assert (np.abs(xy) <= 0.4 + 1e-3).all()  # inside the table's footprint
    # the point cloud the workbench shows goes through the same camera
    points, colors = observation_points(obs)
    assert len(points) == ok.sum() and np.isfinite(points).all()


def test_the_stored_wrist_matrix_is_rigid_but_not_the_wrist_pose(scene):
    # why it must be caught by provenance, not by a rigidity check: the product is a rotation
    M = np.asarray(scene["camera_info"]["robot0_eye_in_hand"]["extrinsics"])
    R = M[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    true = scene["true_wrist_pose"]
    assert np.linalg.norm(M[:3, 3] - true[:3, 3]) > 0.2  # metres off the camera's real position
    # nor is it the camera in the end-effector frame (inv(eef) @ world<-camera)
    # -- it differs from both by construction, so it places no point anywhere meaningful


def test_calibration_file_overrides_and_units_unknown_without_camera_info(imported, tmp_path):
    scene, _ = imported
    src = write_robomimic(tmp_path / "d.hdf5", scene, demos=1)
    cal = tmp_path / "cal.json"
    K = [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]
    cal.write_text(json.dumps({"K": K, "T_world_from_cam": np.eye(4).tolist(), "width": W, "height": H}))
    (p,) = import_dataset("robomimic", src, tmp_path / "o1", calibration=cal)
    ep = open_episode(p)
    np.testing.assert_allclose(ep.camera.K, K)
    assert ep.manifest["source"]["calibration"] == "provided"
    assert "camera_report" in ep.manifest["source"]  # still says what the file recorded
    with h5py.File(src, "a") as f:
        del f["data/demo_0"].attrs["camera_info"]
    (p,) = import_dataset("robomimic", src, tmp_path / "o2")
    ep = open_episode(p)
    assert ep.camera is None and "depth" not in ep.keys and "obs.agentview_depth" in ep.keys
    units = ep.manifest["source"]["depth_units"]
    assert units["unit"] == "unknown" and "camera_info" in units["basis"]
    (p,) = import_dataset("robomimic", src, tmp_path / "o3", depth_key="agentview_depth")
    assert open_episode(p).manifest["source"]["depth_units"]["basis"].startswith("named by depth_key")


def test_non_rigid_extrinsics_and_wrong_size_intrinsics_are_reported(imported, tmp_path):
    scene, _ = imported
    info = json.loads(json.dumps(scene["camera_info"]))
    info["agentview"]["extrinsics"][0][:3] = [1.5 * v for v in info["agentview"]["extrinsics"][0][:3]]
    src = write_robomimic(tmp_path / "d.hdf5", scene, demos=1)
    with h5py.File(src, "a") as f:
        f["data/demo_0"].attrs["camera_info"] = json.dumps(info)
    (p,) = import_dataset("robomimic", src, tmp_path / "o")
    ep = open_episode(p)
    assert ep.camera is None and ep.manifest["source"]["calibration"] == "missing"
    rep = ep.manifest["source"]["camera_report"]["agentview"]
    assert rep["status"] == "not_a_pose" and "not a rigid transform" in rep["why"]
    info = json.loads(json.dumps(scene["camera_info"]))
    info["agentview"]["intrinsics"][0][2] = 100.0
    with h5py.File(src, "a") as f:
        f["data/demo_0"].attrs["camera_info"] = json.dumps(info)
    (p,) = import_dataset("robomimic", src, tmp_path / "o", overwrite=True)
    rep = open_episode(p).manifest["source"]["camera_report"]["agentview"]
    assert rep["status"] == "unused" and f"{W}x{H}" in rep["why"]
    with h5py.File(src, "a") as f:
        f["data/demo_0"].attrs["camera_info"] = "{not json"
    with pytest.raises(ImportFormatError, match="camera_info is not valid JSON"):
        import_dataset("robomimic", src, tmp_path / "o", overwrite=True)


def test_episodes_info_says_which_camera_is_not_a_pose_and_why(imported, tmp_path, capsys):
    scene, paths = imported
    assert episodes_info(paths[0]) == 0
    out = capsys.readouterr().out
    assert "agentview -> rgb: pose" in out
    assert "robot0_eye_in_hand -> wrist: not a pose (not used to place points)" in out
    assert "frames do not chain" in out
    assert "depth: obs/agentview_depth in m" in out
    assert episodes_info(paths[0], json=True) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["calibration"]["cameras"]["robot0_eye_in_hand"]["status"] == "not_a_pose"
    src = write_robomimic(tmp_path / "d.hdf5", scene, demos=1)
    assert import_episodes("robomimic", src, tmp_path / "cli") == 0
    assert open_episode(tmp_path / "cli" / "demo_0").camera is not None
    assert set(CAMERAS) == set(open_episode(tmp_path / "cli" / "demo_0").manifest["source"]["camera_report"])
