"""Pose and calibration readers (dg_plugin.io) against files in the exact published formats.

The 4Seasons files are the real metadata of one recording (../shared/fixtures/4seasons); the
OKVIS2 and TUM samples are written here in the layout those tools produce.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dg_plugin.io import atomic_open, write_atomic
from dg_plugin.io.calib import read_4seasons_camera, read_4seasons_stereo, read_folder_calib, \
    read_kalibr_camchain, rectified_baseline, rectify_fisheye_stereo, write_folder_calib
from dg_plugin.io.poses import match_timestamps, pose_matrix, read_4seasons_keyframe, \
    read_4seasons_result, read_4seasons_times, read_gnss_poses, read_okvis_csv, \
    read_okvis_g2o_observations, read_tum, write_4seasons_result, write_okvis_csv, write_tum

from tests.conftest import shared_fixture  # noqa: E402

FIXTURE = shared_fixture("4seasons")
RECORDING = FIXTURE / "recording_2020-10-07_14-47-51"
CALIBRATION = FIXTURE / "calibration"

pytestmark = pytest.mark.skipif(not FIXTURE.is_dir(), reason="4Seasons fixture missing")


def _rotation_deg(R0: np.ndarray, R1: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(R0.T @ R1).magnitude()))


def test_atomic_writers_still_importable_from_the_package(tmp_path):
    write_atomic(tmp_path / "a.txt", "x")
    with atomic_open(tmp_path / "b.bin") as handle:
        handle.write(b"y")
    assert (tmp_path / "a.txt").read_text() == "x" and (tmp_path / "b.bin").read_bytes() == b"y"


# 4Seasons -------------------------------------------------------------------------------------

def test_4seasons_result_first_line_parsed_by_hand():
    trajectory = read_4seasons_result(RECORDING / "result.txt")
    assert len(trajectory.timestamps) == 10026
    assert trajectory.timestamps[0] == pytest.approx(1602074877.39045, abs=1e-6)
    # First line: t tx ty tz qx qy qz qw with runs of spaces.
    expected = pose_matrix([0.176774297862506, -0.0533624938714062, 0.0079154453787863],
                           [0.00946312093190947, 0.716685283189359, -0.697283814432023,
                            0.00824234997705618])
    np.testing.assert_allclose(trajectory.poses[0], expected, atol=1e-12)
    # The rotation is orthonormal.
    R = trajectory.poses[0][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_4seasons_times_and_result_match_within_2ms():
    times = read_4seasons_times(RECORDING / "times.txt")
    assert len(times.frame_ids) == 10030
    assert times.frame_ids[0] == 1602074877357449216
    # The file's seconds column is the frame id in nanoseconds.
    np.testing.assert_allclose(times.timestamps, times.frame_ids / 1e9, atol=1e-6)
    result = read_4seasons_result(RECORDING / "result.txt")
    index = match_timestamps(times.timestamps, result.timestamps, 0.002)
    # The first frame precedes the VIO start; frames 3 and 4 are missing from result.txt.
    assert index[:6].tolist() == [-1, 0, 1, -1, -1, 2]
    matched = index >= 0
    assert np.abs(times.timestamps[matched] - result.timestamps[index[matched]]).max() < 1e-5


def test_4seasons_keyframe_pose_agrees_with_result_txt():
    """Keyframe camToWorld and result.txt are separate estimates of the same camera pose: a
    swapped quaternion order or a wrong inverse would differ by tens of degrees or metres."""
    times = read_4seasons_times(RECORDING / "times.txt")
    result = read_4seasons_result(RECORDING / "result.txt")
    index = match_timestamps(times.timestamps, result.timestamps, 0.002)
    files = sorted((RECORDING / "KeyFrameData").glob("KeyFrame_*.txt"))
    assert len(files) == 4
    for path in files:
        keyframe = read_4seasons_keyframe(path)
        assert path.stem == f"KeyFrame_{keyframe['frame_id']}"
        frame = int(np.flatnonzero(times.frame_ids == keyframe["frame_id"])[0])
        pose = result.poses[index[frame]]
        assert np.linalg.norm(pose[:3, 3] - keyframe["T_world_cam"][:3, 3]) < 0.03
        assert _rotation_deg(pose[:3, :3], keyframe["T_world_cam"][:3, :3]) < 3.0
        assert keyframe["image_size"] == (800, 400)
        assert keyframe["intrinsics"][0] == pytest.approx(501.4758, abs=0.01)
    first = read_4seasons_keyframe(files[0])
    assert len(first["points"]) == 1958  # npoints in its header
    np.testing.assert_allclose(first["points"][0], [394.0, 5.0, 0.047381])


def test_gnss_poses_header_has_one_column_more_than_rows():
    gnss = read_gnss_poses(RECORDING / "GNSSPoses.txt")
    assert gnss["poses"].shape == (2874, 4, 4)
    assert gnss["frame_ids"][0] == 1602074877390449152
    np.testing.assert_allclose(gnss["poses"][0][:3, 3], [-0.060722, 0.057625, -0.150040])
    assert gnss["scale"][0] == pytest.approx(0.962356)
    assert gnss["fusion_quality"][0] == 2


def test_4seasons_undistorted_calibration_and_baseline():
    camera = read_4seasons_camera(CALIBRATION / "undistorted_calib_0.txt")
    assert camera.image_size == (800, 400)
    np.testing.assert_allclose(camera.K, [[501.4757919305817, 0, 421.7953735163109],
                                          [0, 501.4757919305817, 167.65799492501083],
                                          [0, 0, 1]])
    T = read_4seasons_stereo(CALIBRATION / "undistorted_calib_stereo.txt")
    assert rectified_baseline(T) == pytest.approx(0.3004961618953472)
    with pytest.raises(ValueError, match="not a rectified pair"):
        rectified_baseline(read_4seasons_stereo(CALIBRATION / "calib_stereo.txt"))
    with pytest.raises(ValueError, match=r"calib_0.txt, line 1: .*Pinhole"):
        read_4seasons_camera(CALIBRATION / "calib_0.txt")


def test_opencv_fisheye_rectification_of_kalibr_camchain_reproduces_4seasons_calibration():
    """cv2.fisheye.stereoRectify on the real (distorted, equidistant) camchain gives the
    intrinsics and baseline 4Seasons published for its undistorted images."""
    cameras = read_kalibr_camchain(CALIBRATION / "camchain.yaml")
    assert list(cameras) == ["cam0", "cam1"]
    assert cameras["cam0"].distortion_model == "equidistant"
    np.testing.assert_allclose(cameras["cam1"].T_cn_cnm1[0, 3], -0.3004961618953472)
    rectified = rectify_fisheye_stereo(cameras["cam0"], cameras["cam1"])
    published = read_4seasons_camera(CALIBRATION / "undistorted_calib_0.txt")
    np.testing.assert_allclose(rectified.K, published.K, atol=0.1)
    assert rectified.baseline == pytest.approx(0.3005, abs=2e-4)
    # A raw left pixel maps to the rectified pixel that the rectifying rotation predicts.
    import cv2

    raw = np.array([[[300.0, 200.0]]])
    D0 = cameras["cam0"].distortion_coeffs.reshape(4, 1)
    expected = cv2.fisheye.undistortPoints(raw, cameras["cam0"].K, D0, R=rectified.R_rect_cam0,
                                           P=rectified.K)[0, 0]
    map_x, map_y = rectified.maps0
    x, y = np.round(expected).astype(int)
    assert abs(map_x[y, x] - 300.0) < 1.0 and abs(map_y[y, x] - 200.0) < 1.0


def test_camchain_errors_name_file_line_and_field(tmp_path):
    text = (CALIBRATION / "camchain.yaml").read_text()
    broken = tmp_path / "camchain.yaml"
    broken.write_text(text.replace("  intrinsics: [529.2496538273606, 529.4013679656194, "
                                   "412.4733148308946, 172.1405434152354]\n",
                                   "  intrinsics: [529.2, 529.4]\n"))
    with pytest.raises(ValueError, match=r"camchain.yaml, line 21, cam1.intrinsics: expected 4"):
        read_kalibr_camchain(broken)
    broken.write_text(text.replace("  distortion_model: equidistant\ncam1",
                                   "cam1"))
    with pytest.raises(ValueError, match=r"camchain.yaml, line 1, cam0: missing field "
                                         r"'distortion_model'"):
        read_kalibr_camchain(broken)
    broken.write_text(text.replace("cam_overlaps: [1]", "cam_overlaps: [1"))
    with pytest.raises(ValueError, match=r"camchain.yaml, line \d+: not valid YAML"):
        read_kalibr_camchain(broken)


# TUM, OKVIS2 ----------------------------------------------------------------------------------

def _random_poses(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(count, 3)) * 10
    return poses


def test_tum_sample_parsed_by_hand_and_round_trips(tmp_path):
    sample = tmp_path / "traj.txt"
    sample.write_text("# timestamp tx ty tz qx qy qz qw\n"
                      "1305031102.175304 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248\n"
                      "\n1305031102.211214  1.3303 0.6256 1.6464 0.6579 0.6161 -0.2932 -0.3189\n")
    trajectory = read_tum(sample)
    assert trajectory.timestamps.tolist() == [1305031102.175304, 1305031102.211214]
    q = np.array([0.6574, 0.6126, -0.2949, -0.3248])
    q /= np.linalg.norm(q)
    x, y, z, w = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(trajectory.poses[0][:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(trajectory.poses[0][:3, 3], [1.3405, 0.6266, 1.6575])
    poses = _random_poses(5)
    write_tum(tmp_path / "out.txt", np.arange(5) + 0.5, poses)
    back = read_tum(tmp_path / "out.txt")
    np.testing.assert_allclose(back.poses, poses, atol=1e-12)
    write_4seasons_result(tmp_path / "result.txt", 1602074877.39045 + np.arange(5), poses)
    assert "   " in (tmp_path / "result.txt").read_text().splitlines()[0]
    np.testing.assert_allclose(read_4seasons_result(tmp_path / "result.txt").poses, poses,
                               atol=1e-12)


OKVIS_SAMPLE = (
    "timestamp, p_WS_W_x, p_WS_W_y, p_WS_W_z, q_WS_x, q_WS_y, q_WS_z, q_WS_w, v_WS_W_x, "
    "v_WS_W_y, v_WS_W_z, b_g_x, b_g_y, b_g_z, b_a_x, b_a_y, b_a_z\n"
    "1403636580838555648, 4.688319000000000000e+00, -1.786938000000000000e+00, "
    "7.833800000000000000e-01, -1.530000000000000000e-01, -8.270000000000000000e-01, "
    "-8.220000000000000000e-02, 5.350000000000000000e-01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "
    "0.0, 0.0, 0.0,\n")


def test_okvis_csv_trailing_comma_xyzw_and_round_trip(tmp_path):
    sample = tmp_path / "okvis2-slam_trajectory.csv"
    sample.write_text(OKVIS_SAMPLE)
    trajectory = read_okvis_csv(sample)
    assert trajectory.timestamps[0] == pytest.approx(1403636580.838555648, abs=1e-6)
    expected = Rotation.from_quat([-0.153, -0.827, -0.0822, 0.535]).as_matrix()  # x, y, z, w
    np.testing.assert_allclose(trajectory.poses[0][:3, :3], expected, atol=1e-12)
    np.testing.assert_allclose(trajectory.poses[0][:3, 3], [4.688319, -1.786938, 0.78338])
    poses = _random_poses(4, seed=1)
    stamps = [1403636580838555648 + 50_000_000 * i for i in range(4)]
    write_okvis_csv(tmp_path / "out.csv", stamps, poses)
    assert (tmp_path / "out.csv").read_text().splitlines()[1].endswith(",")
    back = read_okvis_csv(tmp_path / "out.csv")
    np.testing.assert_allclose(back.poses, poses, atol=1e-12)
    np.testing.assert_allclose(back.timestamps, np.array(stamps) / 1e9, atol=1e-6)


def test_okvis_g2o_landmark_observations(tmp_path):
    g2o = tmp_path / "final_map.g2o"
    g2o.write_text(
        "VERTEX_SE3:QUAT_TIME 1 0 0 0 0 0 0 1 1000000000\n"
        "VERTEX_R3:VEL 1 0 0 0\n"
        "FRAME 1 0 1 .1 .2 .3 0 0 0 1 1000000000\n"
        "VERTEX_TRACKXYZ 7 1 2 3 0.5\n"
        "EDGE_OBS 1 0 0 7 10.5 20.5 1 0 0 1\n"
        "EDGE_OBS 1 1 4 8 11.5 21.5 1 0 0 1\n"
        "VERTEX_SE3:QUAT_TIME 2 1 0 0 0 0 0 1 2000000000\n"
        "EDGE_OBS 2 0 3 7 12.5 22.5 1 0 0 1\n"
        "EDGE_OBS 2 0 5 9 13.5 23.5 1 0 0 1\n")
    assert read_okvis_g2o_observations(g2o) == {1.0: {7}, 2.0: {7, 9}}
    assert read_okvis_g2o_observations(g2o, camera_index=1) == {1.0: {8}}
    g2o.write_text("VERTEX_SE3:QUAT_TIME 1 0 0 0 0 0 0 1 1000000000\nEDGE_OBS 1 0\n")
    with pytest.raises(ValueError, match=r"final_map.g2o, line 2: malformed EDGE_OBS"):
        read_okvis_g2o_observations(g2o)


# Malformed lines ------------------------------------------------------------------------------

def _break_line(source: Path, target: Path, line_number: int, replacement: str) -> Path:
    lines = source.read_text().splitlines()
    lines[line_number - 1] = replacement
    target.write_text("\n".join(lines) + "\n")
    return target


@pytest.mark.parametrize("name, reader, line, replacement, message", [
    ("result.txt", read_4seasons_result, 17, "1602074877.9 0.1 0.2 0.3 0 0 0",
     "expected 8 values"),
    ("result.txt", read_4seasons_result, 3, "1602074877.5 0.1 0.2 abc 0 0 0 1", "numbers"),
    ("result.txt", read_4seasons_result, 5, "1602074877.6 0.1 0.2 0.3 0 0 0 0", "unit quaternion"),
    ("times.txt", read_4seasons_times, 40, "1602074878644449536 1602074878.6444 ",
     "expected 3 values"),
    ("times.txt", read_4seasons_times, 2, "1602074877390449152 1602074877.0 0.24",
     "timestamps must increase"),
    ("GNSSPoses.txt", read_gnss_poses, 9, "1602074877390449152,-0.06,0.05", "expected 10"),
])
def test_malformed_line_error_names_file_and_line(tmp_path, name, reader, line, replacement,
                                                  message):
    broken = _break_line(RECORDING / name, tmp_path / name, line, replacement)
    with pytest.raises(ValueError, match=rf"{name}, line {line}: .*{message}"):
        reader(broken)


def test_malformed_tum_and_okvis_lines_name_file_and_line(tmp_path):
    tum = tmp_path / "trajectory.txt"
    tum.write_text("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 nan\n")
    with pytest.raises(ValueError, match=r"trajectory.txt, line 2: .*non-finite"):
        read_tum(tum)
    okvis = tmp_path / "okvis.csv"
    okvis.write_text(OKVIS_SAMPLE + "1403636580888555648, 1.0, 2.0,\n")
    with pytest.raises(ValueError, match=r"okvis.csv, line 3: expected at least 8"):
        read_okvis_csv(okvis)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_tum(tmp_path / "missing.txt")


def test_match_timestamps_nearest_within_tolerance():
    index = match_timestamps([0.0, 1.0, 1.0015, 2.9, 5.0], [3.0, 1.001, 0.0005], 0.002)
    assert index.tolist() == [2, 1, 1, -1, -1]


def test_folder_calib_round_trip_and_errors(tmp_path):
    K = np.array([[500.0, 0, 320.5], [0, 501.0, 240.25], [0, 0, 1]])
    write_folder_calib(tmp_path / "calib.yaml", K, 0.12, (640, 480))
    calib = read_folder_calib(tmp_path / "calib.yaml")
    np.testing.assert_allclose(calib.K, K)
    assert calib.baseline == 0.12 and calib.image_size == (640, 480)
    assert calib.depth_scale == 1000.0
    (tmp_path / "bad.yaml").write_text("K: [500, 500, 320]\nbaseline: 0.1\n")
    with pytest.raises(ValueError, match=r"bad.yaml, line 1: K must be"):
        read_folder_calib(tmp_path / "bad.yaml")
    (tmp_path / "bad.yaml").write_text("K: [500, 500, 320, 240]\n\nbaseline: -1\n")
    with pytest.raises(ValueError, match=r"bad.yaml, line 3: baseline must be"):
        read_folder_calib(tmp_path / "bad.yaml")
    (tmp_path / "bad.yaml").write_text("K: [500, 500, 320, 240]\n")
    with pytest.raises(ValueError, match=r"bad.yaml: missing key 'baseline'"):
        read_folder_calib(tmp_path / "bad.yaml")
    shutil.rmtree(tmp_path)


def test_folder_times_both_forms_and_errors(tmp_path):
    from dg_plugin.io.poses import read_folder_times

    times = tmp_path / "times.txt"
    times.write_text("# stem t\n0000 1.5\n0001 1.6\n")
    stems, values = read_folder_times(times)
    assert stems == ["0000", "0001"] and values.tolist() == [1.5, 1.6]
    times.write_text("1.5\n1.6\n")
    assert read_folder_times(times)[0] is None
    times.write_text("0000 1.5\n0001\n")
    with pytest.raises(ValueError, match=r"times.txt, line 2: expected '<image stem> <t_sec>'"):
        read_folder_times(times)
    times.write_text("0000 1.5\n0001 x\n")
    with pytest.raises(ValueError, match=r"times.txt, line 2: expected a timestamp"):
        read_folder_times(times)
    times.write_text("0000 1.5\n0001 1.4\n")
    with pytest.raises(ValueError, match=r"times.txt, line 2: timestamps must not decrease"):
        read_folder_times(times)
