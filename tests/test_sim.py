"""The street renderer (dg_plugin.sim): determinism, exact geometry, stereo, motion, SIFT, I/O."""

from __future__ import annotations

import numpy as np
import pytest

from dg_plugin.sim import StreetConfig, load_sequence, render_sequence, save_sequence
from dg_plugin.sim.scene import CAR, PEDESTRIAN

NUM_FRAMES = 4


@pytest.fixture(scope="module")
def sequence():
    """Seed 0 at full size (800x400), frames cached since every render costs ~0.5 s."""
    seq = render_sequence(StreetConfig(seed=0, num_frames=NUM_FRAMES, fps=10.0))
    frames = [seq.frame(i) for i in range(NUM_FRAMES)]
    return seq, frames


def _project(K: np.ndarray, T_world_cam: np.ndarray, point_world: np.ndarray):
    point_cam = np.linalg.inv(T_world_cam) @ np.append(point_world, 1.0)
    uvw = K @ point_cam[:3]
    return uvw[:2] / uvw[2], point_cam[2]


def test_same_seed_renders_identical_frames_and_other_seeds_differ(sequence):
    seq, frames = sequence
    again = render_sequence(StreetConfig(seed=0, num_frames=NUM_FRAMES)).frame(1)
    for name in ("image_left", "image_right", "depth", "instance", "semantic", "T_world_cam"):
        np.testing.assert_array_equal(getattr(again, name), getattr(frames[1], name))
    other = render_sequence(StreetConfig(seed=1, num_frames=NUM_FRAMES)).frame(1)
    assert not np.array_equal(other.image_left, frames[1].image_left)
    assert not np.array_equal(other.T_world_cam, frames[1].T_world_cam)


def test_frame_layout_matches_the_interface(sequence):
    seq, frames = sequence
    width, height = seq.image_size
    f = frames[0]
    assert (width, height) == (800, 400) and seq.K.shape == (3, 3) and seq.baseline == 0.3
    assert f.image_left.shape == f.image_right.shape == (height, width)
    assert f.image_left.dtype == np.uint8 and f.depth.dtype == np.float32
    assert f.instance.dtype == np.int32 and f.T_world_cam.shape == (4, 4)
    sky = f.semantic == 0
    assert sky.any() and np.all(~np.isfinite(f.depth[sky])) and np.all(np.isfinite(f.depth[~sky]))
    assert set(np.unique(f.instance)) - {0} <= set(seq.instances)
    # Instance pixels carry the class of their instance; the world (id 0) has no objects.
    for inst_id in set(np.unique(f.instance)) - {0}:
        cls = CAR if seq.instances[inst_id].cls == "car" else PEDESTRIAN
        assert np.all(f.semantic[f.instance == inst_id] == cls)
    assert not np.isin(f.semantic[f.instance == 0], [CAR, PEDESTRIAN]).any()
    classes = {info.cls for info in seq.instances.values() if info.is_moving} & \
        {info.cls for info in seq.instances.values() if not info.is_moving}
    assert classes == {"car", "pedestrian"}  # both classes appear static and moving


def test_box_face_centres_project_to_pixels_with_their_depth_and_id(sequence):
    seq, frames = sequence
    width, height = seq.image_size
    checked = agreed = 0
    for f in frames:
        for inst_id, pose in f.instance_poses.items():
            center, half, _ = seq.instances[inst_id].boxes[0]
            center, half = np.array(center), np.array(half)
            for axis in range(2):  # side faces of the main box, both signs
                for sign in (-1.0, 1.0):
                    local = center.copy()
                    local[axis] += sign * half[axis]
                    normal_world = pose[:3, :3][:, axis] * sign
                    point = pose[:3, :3] @ local + pose[:3, 3]
                    cam = f.T_world_cam[:3, 3]
                    if np.dot(normal_world, cam - point) <= 0:
                        continue  # back face
                    (u, v), z = _project(seq.K, f.T_world_cam, point)
                    col, row = int(round(u)), int(round(v))
                    if not (2 <= col < width - 2 and 2 <= row < height - 2 and 2 < z < 40):
                        continue
                    checked += 1
                    if f.instance[row, col] == inst_id:
                        agreed += 1
                        # The pixel centre is within half a pixel of the face centre.
                        assert f.depth[row, col] == pytest.approx(z, rel=0.03)
    assert checked >= 8
    assert agreed >= 0.6 * checked  # the rest are occluded by nearer objects


def test_static_points_reproject_exactly_between_frames(sequence):
    """Depth + poses of frame 0 predict where static pixels land in frame 1 (sub-pixel)."""
    seq, (f0, f1, *_) = sequence
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(np.isfinite(f0.depth) & (f0.instance == 0))
    pick = rng.choice(len(rows), 400, replace=False)
    rows, cols = rows[pick], cols[pick]
    z = f0.depth[rows, cols].astype(np.float64)
    rays = np.linalg.inv(seq.K) @ np.stack([cols, rows, np.ones_like(cols)]).astype(np.float64)
    world = f0.T_world_cam @ np.vstack([rays * z, np.ones_like(z)])
    cam1 = np.linalg.inv(f1.T_world_cam) @ world
    uv = (seq.K @ cam1[:3])[:2] / cam1[2]
    inside = (uv[0] > 1) & (uv[0] < 798) & (uv[1] > 1) & (uv[1] < 398) & (cam1[2] > 0.5)
    col1, row1 = np.rint(uv[0, inside]).astype(int), np.rint(uv[1, inside]).astype(int)
    visible = np.abs(f1.depth[row1, col1] - cam1[2, inside]) < 0.05 * cam1[2, inside]
    assert visible.mean() > 0.8  # most static points stay visible and land on their depth


def test_right_image_shows_the_left_texture_at_the_disparity(sequence):
    import cv2

    seq, frames = sequence
    f = frames[0]
    focal, baseline = seq.K[0, 0], seq.baseline
    left = f.image_left.astype(np.float32)
    right = f.image_right.astype(np.float32)
    rng = np.random.default_rng(1)
    r = 5
    scores, shifted = [], []
    rows, cols = np.nonzero(np.isfinite(f.depth) & (f.depth < 30))
    for k in rng.permutation(len(rows))[:3000]:
        y, x = rows[k], cols[k]
        if not (r <= y < 400 - r and 40 <= x < 800 - r):
            continue
        depth_patch = f.depth[y - r:y + r + 1, x - r:x + r + 1]
        patch = left[y - r:y + r + 1, x - r:x + r + 1]
        if not np.isfinite(depth_patch).all() or np.ptp(depth_patch) > 0.2 * f.depth[y, x] \
                or patch.std() < 6:
            continue  # depth edges and flat patches
        # Each pixel of the patch at its own disparity (slanted road, facades).
        disparity = focal * baseline / depth_patch.astype(np.float64)
        map_x = (np.arange(x - r, x + r + 1)[None] - disparity).astype(np.float32)
        map_y = np.repeat(np.arange(y - r, y + r + 1)[:, None], 2 * r + 1, 1).astype(np.float32)
        for shift, out in ((0.0, scores), (4.0, shifted)):
            other = cv2.remap(right, map_x + shift, map_y, cv2.INTER_LINEAR)
            a, b = patch - patch.mean(), other - other.mean()
            out.append(float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-9)))
        if len(scores) == 150:
            break
    assert len(scores) >= 100
    assert np.median(scores) > 0.85
    assert np.median(shifted) < np.median(scores) - 0.2  # a wrong disparity is clearly worse


def test_objects_move_at_their_speeds_and_parked_ones_stay(sequence):
    seq, frames = sequence
    dt = frames[1].timestamp - frames[0].timestamp
    assert dt == pytest.approx(0.1)
    speeds = {inst_id: [np.linalg.norm(b.instance_poses[inst_id][:3, 3]
                                       - a.instance_poses[inst_id][:3, 3]) / dt
                        for a, b in zip(frames, frames[1:])] for inst_id in seq.instances}
    for inst_id, info in seq.instances.items():
        if not info.is_moving:
            assert max(speeds[inst_id]) == 0.0
            continue
        low, high = (3.0, 15.0) if info.cls == "car" else (0.5, 2.0)
        # Braking cars slow below `low`, but every mover starts inside the range.
        assert speeds[inst_id][0] <= high + 1e-6 and max(speeds[inst_id]) >= low - 0.3
    for a, b in zip(frames, frames[1:]):
        ego_speed = np.linalg.norm(b.T_world_cam[:3, 3] - a.T_world_cam[:3, 3]) / dt
        assert 5.0 <= ego_speed <= 15.0
        forward = a.T_world_cam[:3, 2]  # camera z in the world: mostly +x, level
        assert forward[0] > 0.99 and abs(forward[2]) < 0.1


def test_moving_instance_pixels_follow_their_pose(sequence):
    """A pixel on a moving car, carried by the car's pose change, lands on the same car."""
    seq, (f0, f1, *_) = sequence
    moving = [i for i, info in seq.instances.items() if info.is_moving and info.cls == "car"]
    mask = np.isin(f0.instance, moving) & (f0.depth < 40)
    rows, cols = np.nonzero(mask)
    assert len(rows) > 200
    z = f0.depth[rows, cols].astype(np.float64)
    rays = np.linalg.inv(seq.K) @ np.stack([cols, rows, np.ones_like(cols)]).astype(np.float64)
    world0 = f0.T_world_cam @ np.vstack([rays * z, np.ones_like(z)])
    ids = f0.instance[rows, cols]
    world1 = np.stack([f1.instance_poses[i] @ np.linalg.inv(f0.instance_poses[i]) @ world0[:, n]
                       for n, i in enumerate(ids)], 1)
    cam1 = np.linalg.inv(f1.T_world_cam) @ world1
    uv = np.rint((seq.K @ cam1[:3])[:2] / cam1[2]).astype(int)
    inside = (uv[0] >= 0) & (uv[0] < 800) & (uv[1] >= 0) & (uv[1] < 400)
    same = f1.instance[uv[1, inside], uv[0, inside]] == ids[inside]
    assert same.mean() > 0.85
    # The texture moves with the car: patches around a pixel and around its predicted position
    # agree, far better than around where the pixel would be if the car had stood still.
    static1 = np.linalg.inv(f1.T_world_cam) @ world0
    uv_static = np.rint((seq.K @ static1[:3])[:2] / static1[2]).astype(int)
    r = 4
    scores, static_scores = [], []
    for n in np.nonzero(inside)[0]:
        y, x = rows[n], cols[n]
        if np.abs(uv[:, n] - uv_static[:, n]).max() < 3:
            continue  # too slow to tell the two apart
        patch = f0.image_left[y - r:y + r + 1, x - r:x + r + 1].astype(np.float64)
        if patch.shape != (2 * r + 1, 2 * r + 1) or patch.std() < 8 or \
                np.any(f0.instance[y - r:y + r + 1, x - r:x + r + 1] != ids[n]):
            continue
        for (u1, v1), out in ((uv[:, n], scores), (uv_static[:, n], static_scores)):
            other = f1.image_left[v1 - r:v1 + r + 1, u1 - r:u1 + r + 1].astype(np.float64)
            if other.shape != patch.shape:
                break
            a, b = patch - patch.mean(), other - other.mean()
            out.append((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-9))
        if len(scores) >= 200:
            break
    n = min(len(scores), len(static_scores))
    assert n >= 30
    assert np.median(scores[:n]) > 0.85
    assert np.median(scores[:n]) > np.median(static_scores[:n]) + 0.1


def test_sift_finds_many_keypoints_and_consistent_static_matches(sequence):
    import cv2

    seq, (f0, f1, *_) = sequence
    sift = cv2.SIFT_create()
    kp0, des0 = sift.detectAndCompute(f0.image_left, None)
    kp1, des1 = sift.detectAndCompute(f1.image_left, None)
    assert len(kp0) > 500 and len(kp1) > 500
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des0, des1, k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    p0 = np.array([kp0[m.queryIdx].pt for m in good])
    p1 = np.array([kp1[m.trainIdx].pt for m in good])
    cols, rows = np.rint(p0).astype(int).T
    static = (f0.instance[rows, cols] == 0) & np.isfinite(f0.depth[rows, cols])
    z = f0.depth[rows, cols][static].astype(np.float64)
    rays = np.linalg.inv(seq.K) @ np.vstack([p0[static].T, np.ones(static.sum())])
    world = f0.T_world_cam @ np.vstack([rays * z, np.ones_like(z)])
    cam1 = np.linalg.inv(f1.T_world_cam) @ world
    predicted = ((seq.K @ cam1[:3])[:2] / cam1[2]).T
    error = np.linalg.norm(predicted - p1[static], axis=1)
    assert static.sum() > 150
    assert (error < 2.0).sum() > 150 and (error < 2.0).mean() > 0.8


def test_save_and_load_round_trip_is_exact(sequence, tmp_path):
    seq, frames = sequence
    small = render_sequence(StreetConfig(seed=3, num_frames=2, image_size=(160, 80),
                                         focal_length=100.0))
    save_sequence(small, tmp_path / "seq")
    assert not list((tmp_path / "seq").rglob("*.tmp"))
    assert (tmp_path / "seq" / "left" / "000001.png").is_file()
    loaded = load_sequence(tmp_path / "seq")
    assert loaded.num_frames == 2 and loaded.image_size == (160, 80)
    assert loaded.baseline == small.baseline and np.array_equal(loaded.K, small.K)
    assert loaded.instances == small.instances and loaded.config == small.config
    for i in range(2):
        a, b = small.frame(i), loaded.frame(i)
        assert a.timestamp == b.timestamp
        for name in ("image_left", "image_right", "depth", "instance", "semantic", "T_world_cam"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
            assert getattr(a, name).dtype == getattr(b, name).dtype, name
        assert a.instance_poses.keys() == b.instance_poses.keys()
        for k in a.instance_poses:
            np.testing.assert_array_equal(a.instance_poses[k], b.instance_poses[k])


def test_bad_config_is_refused_with_a_named_error():
    with pytest.raises(ValueError, match="car_speed"):
        StreetConfig(car_speed=(10.0, 3.0))
    with pytest.raises(IndexError):
        render_sequence(StreetConfig(num_frames=2, image_size=(64, 32))).frame(2)


# Graded VO scenes (dg_plugin.sim.presets) -------------------------------------------------------

def test_default_scene_is_unchanged_by_the_scripted_car_option():
    from dg_plugin.sim.scene import add_scripted_cars, generate_scene

    config = StreetConfig(seed=5, num_frames=4, image_size=(96, 48), focal_length=60.0)
    scene = generate_scene(config)
    assert add_scripted_cars(scene, ()) is scene
    plain, empty = render_sequence(config), render_sequence(config, ())
    assert plain.instances == empty.instances and plain.scripted_cars == ()
    np.testing.assert_array_equal(plain.frame(2).image_left, empty.frame(2).image_left)


def test_high_grade_cars_pass_and_lead_the_ego_as_scripted():
    from dg_plugin.sim.presets import vo_scene
    from dg_plugin.sim.scene import add_scripted_cars, generate_scene

    config, cars = vo_scene("high", seed=0, num_frames=60, image_size=(96, 48))
    base = generate_scene(config)
    scene = add_scripted_cars(base, cars)
    # The sampled part of the scene is the same as without the scripted cars.
    assert scene.objects[:len(base.objects)] == base.objects
    oncoming, overtaking, lead = scene.objects[len(base.objects):]
    assert all(obj.is_moving and obj.cls == "car" for obj in (oncoming, overtaking, lead))
    duration, lane = config.duration, config.lane_width
    ego_x = lambda t: scene.ego.T_world_cam(t)[0, 3]  # noqa: E731
    for obj, car, direction in ((oncoming, cars[0], -1.0), (overtaking, cars[1], 1.0)):
        t_pass = car.pass_fraction * duration
        # Level with the camera at t_pass, one lane to the side, ahead before / behind after
        # (oncoming) or behind before / ahead after (overtaking).
        assert obj.motion.pose(t_pass)[0, 3] == pytest.approx(ego_x(t_pass), abs=1e-9)
        assert abs(obj.motion.pose(t_pass)[1, 3] - scene.ego.y_lane) == pytest.approx(lane)
        before = obj.motion.pose(0.0)[0, 3] - ego_x(0.0)
        after = obj.motion.pose(duration)[0, 3] - ego_x(duration)
        assert -direction * before > 5.0 and direction * after > 5.0
    # The lead car keeps its gap exactly: it moves in the world, not relative to the ego.
    gaps = [lead.motion.pose(t)[0, 3] - ego_x(t) for t in np.linspace(0, duration, 7)]
    np.testing.assert_allclose(gaps, cars[2].gap, atol=1e-9)
    assert lead.motion.pose(duration)[0, 3] - lead.motion.pose(0)[0, 3] > 8.0 * duration * 0.9


def test_vo_grades_order_the_moving_objects_and_round_trip(tmp_path):
    from dg_plugin.sim.presets import vo_scene

    counts = {}
    for grade in ("low", "medium", "high"):
        config, cars = vo_scene(grade, seed=1, num_frames=3, image_size=(96, 48),
                                focal_length=60.0)
        seq = render_sequence(config, cars)
        counts[grade] = sum(info.is_moving for info in seq.instances.values())
    assert counts["low"] < counts["medium"] < counts["high"]
    with pytest.raises(ValueError, match="unknown VO grade"):
        vo_scene("extreme")
    config, cars = vo_scene("high", seed=1, num_frames=2, image_size=(96, 48), focal_length=60.0)
    seq = render_sequence(config, cars)
    loaded = load_sequence(save_sequence(seq, tmp_path / "high"))
    assert loaded.scripted_cars == cars and loaded.config == config
    np.testing.assert_array_equal(loaded.frame(1).instance, seq.frame(1).instance)
