"""The rendered world: seeded determinism, exact projection and disparity, occlusion, the keep-out area."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from services.camera.render import StereoRenderer
from services.camera.rig import StereoRig, body_from_camera, camera_from_world, project
from services.camera.world import Texture, World, build_world, default_keep_out


@pytest.fixture(scope="module")
def world() -> World:
    return build_world("asphalt", seed=0)


def checker(squares: int = 8, size: int = 256) -> np.ndarray:
    cell = size // squares
    i = np.arange(size) // cell
    return np.where((i[:, None] + i[None, :]) % 2 == 0, 230, 25).astype(np.uint8)


def board_world(base: World, x_m: float = 10.0, extra: list[np.ndarray] | None = None) -> World:
    """The ground of ``base`` and one 2 m x 2 m checkerboard facing -x at ``x_m`` (plus ``extra`` quads)."""
    board = np.array([[x_m, 1.0, 2.5], [x_m, -1.0, 2.5], [x_m, -1.0, 0.5], [x_m, 1.0, 0.5]])
    quads = [board, *(extra or [])]
    textures = (Texture.of(checker()), Texture.of(np.full((16, 16), 3, np.uint8)))
    return dataclasses.replace(
        base,
        quads=np.array(quads),
        quad_texture=np.array([0] + [1] * (len(quads) - 1), dtype=np.int32),
        quad_shade=np.ones(len(quads), dtype=np.float32),
        textures=textures,
    )


def board_corners(x_m: float = 10.0) -> np.ndarray:
    """World positions of the board's inner checker corners (every square is 0.25 m)."""
    pts = [(x_m, 1.0 - 0.25 * i, 2.5 - 0.25 * j) for i in range(1, 8) for j in range(1, 8)]
    return np.array(pts)


def refine(img: np.ndarray, guess: np.ndarray, cell_px: float) -> np.ndarray:
    """Sub-pixel corners near ``guess``, with a window that stays inside one checker cell."""
    pts = guess.astype(np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    win = max(2, min(4, int(cell_px / 2) - 1))
    return cv2.cornerSubPix(img, pts, (win, win), (-1, -1), crit).reshape(-1, 2)


def test_same_seed_renders_identical_pairs_and_another_seed_differs(world: World) -> None:
    again = build_world("asphalt", seed=0)
    assert np.array_equal(world.quads, again.quads)
    assert all(
        np.array_equal(a, b)
        for la, lb in zip(world.ground, again.ground, strict=True)
        for a, b in zip(la.levels, lb.levels, strict=True)
    )
    r1, r2 = StereoRenderer(world, noise_seed=3), StereoRenderer(again, noise_seed=3)
    for pose in [(0.0, 0.0, 1.57), (2.0, 9.0, 0.3), (-3.0, 18.0, -2.0)]:
        for a, b in zip(r1.render(*pose, noise_key=7), r2.render(*pose, noise_key=7), strict=True):
            assert np.array_equal(a, b), f"pose {pose}: same seeds must give the same pixels"
    left, _ = r1.render(0.0, 9.0, 0.3, noise_key=7)
    assert not np.array_equal(left, r1.render(0.0, 9.0, 0.3, noise_key=8)[0]), "noise is keyed per frame"
    noisy = StereoRenderer(world, noise_seed=4).render(0.0, 9.0, 0.3, noise_key=7)[0]
    assert not np.array_equal(left, noisy), "another noise seed gives other noise"
    other = build_world("asphalt", seed=1)
    assert not np.array_equal(world.quads, other.quads), "another world seed gives another layout"


def test_noise_has_the_rig_sigma(world: World) -> None:
    r = StereoRenderer(world, noise_seed=0)
    clean = r.render_view(0.0, 9.0, 0.3, noise_key=None).astype(float)
    noisy = r.render_view(0.0, 9.0, 0.3, noise_key=5).astype(float)
    mid = (clean > 20) & (clean < 235)  # away from saturation
    sigma = float(np.std((noisy - clean)[mid]))
    assert abs(sigma - r.rig.noise_sigma_grey) < 0.2, sigma


@pytest.mark.parametrize("x_m", [6.0, 10.0, 16.0])
def test_world_points_project_to_the_rendered_pixel_and_disparity_is_fb_over_z(
    world: World, x_m: float
) -> None:
    rig = StereoRig()
    r = StereoRenderer(board_world(world, x_m), rig, noise_seed=0)
    pose = (0.0, 0.0, 0.0)
    left, right = r.render(*pose, noise_key=None)
    pts = np.c_[board_corners(x_m), np.ones(49)]
    cam_l = (camera_from_world(rig, *pose) @ pts.T).T[:, :3]
    cam_r = (camera_from_world(rig, *pose, right=True) @ pts.T).T[:, :3]
    uv_l, uv_r = project(rig, cam_l), project(rig, cam_r)
    assert np.allclose(cam_l[:, 1:], cam_r[:, 1:]) and np.allclose(cam_l[:, 0] - cam_r[:, 0], rig.baseline_m)
    cell_px = rig.fx_px * 0.25 / float(cam_l[:, 2].mean())
    got_l, got_r = refine(left, np.round(uv_l), cell_px), refine(right, np.round(uv_r), cell_px)
    err_l = np.linalg.norm(got_l - uv_l, axis=1)
    err_r = np.linalg.norm(got_r - uv_r, axis=1)
    assert err_l.max() < 0.5 and err_r.max() < 0.5, (
        f"at {x_m} m: max error {err_l.max():.3f} / {err_r.max():.3f} px"
    )
    disparity = got_l[:, 0] - got_r[:, 0]
    expected = rig.fx_px * rig.baseline_m / cam_l[:, 2]
    assert np.abs(disparity - expected).max() < 0.5, (
        f"at {x_m} m: disparity {disparity[:3]} vs fb/z {expected[:3]}"
    )
    assert np.abs(got_l[:, 1] - got_r[:, 1]).max() < 0.5, "rectified: a point lies on the same row in both"


def test_a_nearer_quad_occludes_in_both_images_at_its_own_disparity(world: World) -> None:
    rig = StereoRig()
    # A dark 0.5 m square 4 m in front of the board at 10 m, both facing the camera.
    blocker = np.array([[6.0, 0.25, 1.75], [6.0, -0.25, 1.75], [6.0, -0.25, 1.25], [6.0, 0.25, 1.25]])
    r = StereoRenderer(board_world(world, 10.0, [blocker]), rig, noise_seed=0)
    for right in (False, True):
        img = r.render_view(0.0, 0.0, 0.0, right=right, noise_key=None)
        centre = np.array([[6.0, 0.0, 1.5, 1.0]])
        u, v = project(rig, (camera_from_world(rig, 0.0, 0.0, 0.0, right) @ centre.T).T[:, :3])[0]
        patch = img[round(v) - 5 : round(v) + 6, round(u) - 5 : round(u) + 6]
        # The square is grey 3 plus 6 m of haze; the board behind it is 25 or 230.
        assert patch.max() <= 12, f"{'right' if right else 'left'}: the nearer square must hide the board"
    # Drawn in the other order the result is the same: the depth test, not the drawing order, decides.
    swapped = dataclasses.replace(
        r.world, quads=r.world.quads[::-1].copy(), quad_texture=r.world.quad_texture[::-1].copy()
    )
    again = StereoRenderer(swapped, rig, noise_seed=0).render(0.0, 0.0, 0.0, noise_key=None)
    assert all(
        np.array_equal(a, b) for a, b in zip(again, r.render(0.0, 0.0, 0.0, noise_key=None), strict=True)
    )


def test_a_quad_behind_the_camera_or_crossing_it_does_not_break_the_frame(world: World) -> None:
    # One quad fully behind the camera, one crossing the near plane beside it.
    behind = np.array([[-5.0, 1.0, 2.0], [-5.0, -1.0, 2.0], [-5.0, -1.0, 1.0], [-5.0, 1.0, 1.0]])
    crossing = np.array([[-2.0, 3.0, 2.0], [4.0, 3.0, 2.0], [4.0, 3.0, 0.0], [-2.0, 3.0, 0.0]])
    r = StereoRenderer(board_world(world, 10.0, [behind, crossing]), noise_seed=0)
    left, right = r.render(0.0, 0.0, 0.0, noise_key=0)
    assert left.shape == (480, 640) and left.dtype == np.uint8 and right.shape == left.shape


def test_structure_stays_out_of_the_goal_area_and_within_range(world: World) -> None:
    keep = default_keep_out()
    for terrain in ("asphalt", "soft"):
        w = world if terrain == "asphalt" else build_world(terrain, 0)
        corners = w.quads.reshape(-1, 3)
        inside = (
            (corners[:, 0] > keep.x_min)
            & (corners[:, 0] < keep.x_max)
            & (corners[:, 1] > keep.y_min)
            & (corners[:, 1] < keep.y_max)
        )
        assert not inside.any(), f"{terrain}: a structure corner lies in the keep-out area"
        d = np.array([keep.distance(x, y) for _, x, y, _ in w.objects])
        assert len(w.objects) > 50 and d.min() >= 0.5 and d.max() <= 80.0 + 1e-9, terrain
        kinds = {k for k, *_ in w.objects}
        assert len(kinds) >= 4, f"{terrain}: {kinds}"


def test_the_ground_has_orb_corners_near_and_far(world: World) -> None:
    r = StereoRenderer(world, noise_seed=0)
    orb = cv2.ORB_create(5000)
    rig = r.rig
    R = body_from_camera(rig)[:3, :3]
    for theta in (0.0, 1.6, 3.1):
        left = r.render_view(0.0, 9.0, theta, noise_key=1)
        # Ground distance of each row (camera centre column): only ground rows below the horizon count.
        rows = []
        for kp in orb.detect(left, None):
            u, v = kp.pt
            ray = R @ np.array([(u - rig.cx_px) / rig.fx_px, (v - rig.cy_px) / rig.fy_px, 1.0])
            if ray[2] < -1e-6:
                rows.append(rig.mount_height_m / -ray[2] * np.hypot(ray[0], ray[1]))
        dist = np.array(rows)
        assert ((dist > 2.0) & (dist < 8.0)).sum() >= 200, f"theta {theta}: near ground corners"
        assert ((dist > 8.0) & (dist < 20.0)).sum() >= 20, f"theta {theta}: far ground corners"
