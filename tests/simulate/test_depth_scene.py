"""Renderer 2: per-object depth with true parallax, real camera motion, exact ground truth, odometry and depth."""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json

import numpy as np
import pytest

from pepperq.capture.ground_truth import load_ground_truth
from pepperq.capture.manifest import load_manifest
from pepperq.capture.odometry import box_depth_m, load_odometry, read_depth_m
from pepperq.simulate import FarmSpec, iter_frames, simulate_farm
from pepperq.simulate.camera import FRUIT_WIDTH_M, MotionSpec, focal_px
from pepperq.simulate.depth_scene import DEPTH_RANGES, DepthScene

STEADY = MotionSpec(speed_fw_per_frame=0.3, speed_variation=0, stops_per_capture=0, drop_rate=0, shake=0)
BASE = FarmSpec(
    seed=5,
    start_date=dt.date(2026, 10, 1),
    days=1,
    rows=("row-01",),
    sub_regions_per_row=1,
    frames_per_sub_region=24,
    foliage=("sparse",),
    frame_size=(192, 144),
    fruit_per_m=40.0,
    quality_mix=(0.4, 0.2, 0.4),
    write_depth=True,
    motion=STEADY,
)


def _scene(spec: FarmSpec = BASE) -> tuple[DepthScene, list]:
    scene = DepthScene(spec, spec.rows[0], spec.dates[0], 0)
    return scene, list(scene.frames())


def test_renderer1_default_render_is_byte_identical_to_before():
    """motion=None keeps renderer 1: a pinned digest of a default-config render (computed before renderer 2)."""
    spec = FarmSpec(seed=11, start_date=dt.date(2026, 11, 2), days=1, rows=("row-01",), sub_regions_per_row=1,
                    frames_per_sub_region=12, frame_size=(96, 72), write_depth=True)
    assert spec.renderer == 1
    h = hashlib.sha256()
    for _i, img, t in iter_frames(spec, spec.dates[0], "row-01", 0, compress=False):
        for a in (img, t.xyxy, t.fruit_id, t.visible_fraction):
            h.update(a.tobytes())
    assert h.hexdigest() == "57a7c5542336161d7bc4ed084157a48fb97b4c096dceba81280d78a741c30bd2"


def test_speed_in_fruit_widths_sets_the_farm_speed():
    spec = dataclasses.replace(BASE, frame_rate_hz=10.0, motion=dataclasses.replace(STEADY, speed_fw_per_frame=1.5))
    assert spec.renderer == 2
    assert spec.speed_m_s == pytest.approx(1.5 * FRUIT_WIDTH_M * 10.0)
    assert spec.step_m == pytest.approx(1.5 * FRUIT_WIDTH_M)
    with pytest.raises(ValueError, match="FarmSpec.motion must be None or a MotionSpec"):
        FarmSpec(motion={"speed_fw_per_frame": 1})


def test_objects_have_their_own_depths_in_range():
    scene, _frames = _scene()
    z = np.array([it.z_m for it in scene.items])
    assert z.min() >= 0.3 - 1e-9 and z.max() <= 0.8 + 1e-9
    assert len(np.unique(np.round(z, 4))) > 0.9 * len(z)  # not five flat layers
    lo = min(DEPTH_RANGES["fruit_back"][0], DEPTH_RANGES["fruit_front"][0])
    assert scene.fruit_z_m.min() >= lo and scene.fruit_z_m.max() <= DEPTH_RANGES["fruit_back"][1]


def _tracks(frames):
    """fruit id -> {frame: (centre x, centre y, box, visible fraction)}."""
    out: dict[int, dict[int, tuple]] = {}
    for _img, _depth, t in frames:
        for fid, b, vf in zip(t.fruit_id.tolist(), t.xyxy, t.visible_fraction.tolist()):
            out.setdefault(fid, {})[t.index] = ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b, vf)
    return out


def test_fruit_box_moves_by_f_dx_over_z_near_faster_than_far():
    spec = dataclasses.replace(BASE, frames_per_sub_region=40, foliage=("sparse",), fruit_per_m=30.0)
    scene, frames = _scene(spec)
    f, W = focal_px(spec.frame_size[0]), spec.frame_size[0]
    z_of = {fr.fruit_id: z for fr, z in zip(scene.fruit, scene.fruit_z_m)}
    odo = scene.odometry()
    speeds = []
    checked = 0
    for fid, seen in _tracks(frames).items():
        # Frames where the whole fruit is in view and unoccluded: its box is its silhouette.
        full = sorted(i for i, (_x, _y, b, vf) in seen.items() if vf >= 0.9999 and b[0] > 0 and b[2] < W)
        if len(full) < 4:
            continue
        i, j = full[0], full[-1]
        predicted = -f * (odo.x_m[j] - odo.x_m[i]) / z_of[fid]
        measured = seen[j][0] - seen[i][0]
        assert measured == pytest.approx(predicted, abs=1.01), (fid, z_of[fid])
        # Frame to frame, within the pixel grid's rounding.
        for a, b in zip(full, full[1:]):
            step = -f * (odo.x_m[b] - odo.x_m[a]) / z_of[fid]
            assert abs((seen[b][0] - seen[a][0]) - step) <= 1.01
        # The vertical position stays put: no shake in this motion.
        assert abs(seen[j][1] - seen[i][1]) <= 0.5
        speeds.append((z_of[fid], measured / (j - i)))
        checked += 1
    assert checked >= 3
    speeds.sort()
    near, far = speeds[0], speeds[-1]
    assert far[0] - near[0] > 0.05
    assert abs(near[1]) > abs(far[1]) * 1.1  # near fruit move faster
    # In fruit widths per frame the speed is the same at every depth.
    for z, px_per_frame in speeds:
        assert abs(px_per_frame) / (f * FRUIT_WIDTH_M / z) == pytest.approx(0.3, rel=0.08)


def test_near_leaves_faster_than_the_backdrop():
    scene, _frames = _scene()
    u0, _ = scene._positions(0)
    u1, _ = scene._positions(1)
    du = np.abs(u1 - u0)
    z = scene._z
    front, wall = du[z < 0.36], du[z > 0.7]
    assert front.min() > wall.max()
    backdrop = scene.f * abs(scene.x_cam_m[1] - scene.x_cam_m[0]) / 1.9
    assert backdrop < wall.min()


def test_renderer2_is_deterministic_and_seeded():
    a = [img for img, _d, _t in _scene()[1][:6]]
    b = [img for img, _d, _t in _scene()[1][:6]]
    c = [img for img, _d, _t in _scene(dataclasses.replace(BASE, seed=6))[1][:6]]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


def test_boxes_cover_red_fruit_pixels_with_shake():
    spec = dataclasses.replace(BASE, motion=MotionSpec(speed_fw_per_frame=0.4, shake=2.0, stops_per_capture=0))
    scene, frames = _scene(spec)
    assert np.abs(scene.trajectory.roll_rad).max() > 0
    checked = 0
    for img, _depth, t in frames:
        area = (t.xyxy[:, 2] - t.xyxy[:, 0]) * (t.xyxy[:, 3] - t.xyxy[:, 1])
        assert (t.visible_px <= area).all() and (t.visible_px >= 1).all()
        assert (t.xyxy[:, :2] >= 0).all() and (t.xyxy[:, 2] <= spec.frame_size[0]).all()
        assert (t.xyxy[:, 3] <= spec.frame_size[1]).all()
        b, g, r = (img[..., k].astype(int) for k in range(3))
        for (x1, y1, x2, y2), q, vf in zip(t.xyxy.astype(int), t.quality, t.visible_fraction):
            if q == 2 and vf > 0.9 and (x2 - x1) * (y2 - y1) >= 30:
                assert ((r[y1:y2, x1:x2] - g[y1:y2, x1:x2]) > 40).mean() > 0.4
                checked += 1
    assert checked >= 3


def test_written_capture_has_odometry_intrinsics_depth_and_camera_truth(tmp_path):
    motion = MotionSpec(speed_fw_per_frame=0.5, stops_per_capture=2, drop_rate=0.1, shake=1.0)
    spec = dataclasses.replace(BASE, frames_per_sub_region=30, motion=motion)
    (ref,) = simulate_farm(tmp_path, spec)
    m = load_manifest(ref.path)
    assert m.intrinsics is not None and m.intrinsics.fx == pytest.approx(focal_px(192))
    assert (m.intrinsics.cx, m.intrinsics.cy) == (96.0, 72.0)
    odo = load_odometry(ref.path, m)
    assert len(odo) == 30 and np.all(np.diff(odo.timestamp_s) > 0)
    scene = DepthScene(spec, "row-01", spec.dates[0], 0)
    np.testing.assert_allclose(odo.x_m, scene.x_cam_m, atol=2e-6)
    np.testing.assert_allclose(odo.timestamp_s, scene.trajectory.timestamp_s, atol=2e-6)
    cam = np.genfromtxt(ref.path / "ground_truth" / "camera.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(cam["dropped_before"], scene.trajectory.dropped_before)
    assert scene.trajectory.dropped_before.sum() >= 1  # with these draws: the file shows drops
    counts = json.loads((ref.path / "ground_truth" / "counts.json").read_text())
    assert counts["renderer"] == 2 and counts["motion"]["drop_rate"] == 0.1
    z_of = {fr["fruit_id"]: fr["z_m"] for fr in counts["fruit"]}
    gt = load_ground_truth(ref.path, m)
    # Depth at well-visible fruit is the fruit's own distance.
    checked = 0
    for i in range(0, 30, 3):
        depth = read_depth_m(ref.path, i, m)
        rows = gt.frame_rows(i)
        sel = (gt.visible_fraction[rows] > 0.9) & np.isin(gt.fruit_id[rows], list(z_of))
        if not sel.any():
            continue
        got = box_depth_m(depth, gt.xyxy[rows][sel], inner=0.3)
        want = np.array([z_of[int(k)] for k in gt.fruit_id[rows][sel]])
        np.testing.assert_allclose(got, want, atol=0.0015)
        checked += int(sel.sum())
    assert checked >= 3


def test_renderer1_capture_gets_steady_odometry(tmp_path):
    spec = dataclasses.replace(BASE, motion=None, frames_per_sub_region=8)
    (ref,) = simulate_farm(tmp_path, spec)
    m = load_manifest(ref.path)
    odo = load_odometry(ref.path, m)
    np.testing.assert_allclose(np.diff(odo.timestamp_s), 1 / spec.frame_rate_hz, atol=2e-6)
    np.testing.assert_allclose(np.diff(odo.x_m), spec.step_m, atol=2e-6)
    assert not (ref.path / "ground_truth" / "camera.csv").exists()


def test_left_to_right_moves_fruit_right_and_odometry_decreases():
    spec = dataclasses.replace(BASE, direction="left_to_right", frames_per_sub_region=12)
    scene, frames = _scene(spec)
    odo = scene.odometry()
    assert np.all(np.diff(odo.x_m) < 0)
    moved = []
    for seen in _tracks(frames).values():
        full = sorted(i for i, (_x, _y, b, vf) in seen.items() if vf >= 0.9999 and b[0] > 0 and b[2] < 192)
        if len(full) >= 2:
            moved.append(seen[full[-1]][0] - seen[full[0]][0])
    assert moved and all(m > 0 for m in moved)


def test_empty_and_one_frame_captures(tmp_path):
    spec = dataclasses.replace(BASE, fruit_per_m=0.0, frames_per_sub_region=1, output="video")
    (ref,) = simulate_farm(tmp_path, spec)
    m = load_manifest(ref.path)
    gt = load_ground_truth(ref.path, m)
    assert len(gt.fruit_id) == 0 and gt.counts == {"green": 0, "mixed": 0, "red": 0}
    assert len(load_odometry(ref.path, m)) == 1
    _scene_, frames = _scene(spec)
    (img, depth, truth), = frames
    assert img.shape == (144, 192, 3) and depth.shape == (144, 192) and truth.xyxy.shape == (0, 4)


def test_written_odometry_and_depth_predict_each_fruits_shift(tmp_path):
    """The contract a motion estimator relies on: -fx * dx / Z from odometry.csv and the depth PNG at the box
    gives each fully visible fruit's box shift, for fruit at different depths (no shake in this motion)."""
    spec = dataclasses.replace(BASE, frames_per_sub_region=20, motion=dataclasses.replace(STEADY, speed_variation=0.4))
    (ref,) = simulate_farm(tmp_path, spec)
    m = load_manifest(ref.path)
    odo = load_odometry(ref.path, m)
    gt = load_ground_truth(ref.path, m)
    depths, checked = set(), 0
    for i in range(19):
        a, b = gt.frame_rows(i), gt.frame_rows(i + 1)
        depth = read_depth_m(ref.path, i, m)
        for ra in a:
            fid = gt.fruit_id[ra]
            rb = b[gt.fruit_id[b] == fid]
            if len(rb) != 1 or gt.visible_fraction[ra] < 0.9999 or gt.visible_fraction[rb[0]] < 0.9999:
                continue
            box_a, box_b = gt.xyxy[ra], gt.xyxy[rb[0]]
            if box_a[0] <= 0 or box_b[0] <= 0 or box_a[2] >= 192 or box_b[2] >= 192:
                continue
            z = float(box_depth_m(depth, box_a[None], inner=0.3)[0])
            predicted = odo.image_shift_px(i, i + 1, z, m.intrinsics.fx)
            measured = (box_b[0] + box_b[2]) / 2 - (box_a[0] + box_a[2]) / 2
            assert abs(measured - predicted) <= 1.01, (i, int(fid), z)
            depths.add(round(z, 2))
            checked += 1
    assert checked >= 10 and len(depths) >= 3


def _ripe_fruit_colour(scene: DepthScene) -> np.ndarray:
    """Mean BGR (un-premultiplied) of the ripe fruit's sprites in a scene."""
    means = []
    for it in scene.items:
        if it.kind == "fruit" and scene.fruit[it.fruit_index].quality == 2:
            color, alpha, mask, _ = it.sprite
            means.append(color[mask].mean(axis=0) / alpha[mask].mean())
    assert means, "the scene has no ripe fruit"
    return np.mean(means, axis=0)


def test_renderer2_draws_the_farms_variety():
    """The variety's ripe colour reaches renderer 2's fruit (it drew Red Jet whatever the farm said)."""
    b, g, r = _ripe_fruit_colour(DepthScene(BASE, "row-01", BASE.dates[0], 0))
    assert r > 2.5 * g and r > 2.5 * b
    yellow = dataclasses.replace(BASE, variety="yellow")
    b, g, r = _ripe_fruit_colour(DepthScene(yellow, "row-01", yellow.dates[0], 0))
    assert g > 1.5 * b and g > 0.6 * r


def test_renderer2_randomises_like_renderer1():
    """randomise=True changes renderer 2's frames (backdrop, leaves, fruit gloss, camera), reproducibly, and
    keeps the crop: every fruit visible in the plain frame stays visible (holes only uncover)."""
    spec = dataclasses.replace(BASE, frames_per_sub_region=6, write_depth=False)
    plain = _scene(spec)[1]
    rand = _scene(dataclasses.replace(spec, randomise=True))[1]
    again = _scene(dataclasses.replace(spec, randomise=True))[1]
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(rand, again))
    assert not np.array_equal(plain[0][0], rand[0][0])
    for (_, _, a), (_, _, b) in zip(plain, rand):
        assert set(a.fruit_id.tolist()) <= set(b.fruit_id.tolist())
    scene = DepthScene(dataclasses.replace(spec, randomise=True), "row-01", spec.dates[0], 0)
    plain_scene = DepthScene(spec, "row-01", spec.dates[0], 0)
    # Glossy fruit: the randomised sprites are not the plain ones; so are the leaves (holes, yellowing).
    assert not np.allclose(_ripe_fruit_colour(scene), _ripe_fruit_colour(plain_scene))
    leaves = [n for n, it in enumerate(scene.items) if it.kind == "leaf"]
    differ = sum(not np.array_equal(scene._make_sprite(scene.items[n])[1], plain_scene._make_sprite(plain_scene.items[n])[1])
                 for n in leaves)
    assert differ > 0.1 * len(leaves)
