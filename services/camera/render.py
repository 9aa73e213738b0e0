"""Render a rectified stereo pair of a :class:`~services.camera.world.World` with OpenCV and numpy.

Chosen by measurement (``goalreach bench camera``; the README of this package has the numbers): one
pybullet TinyRenderer image of a simpler scene cost 57 ms, this renderer draws a full stereo pair in well
under the 15 ms budget on one core. Two facts make it cheap and exact:

- The robot is planar and the rig is rigid, so the ground point seen by each pixel, relative to the body,
  never changes. The ground coordinates, their depth, their footprint (how much ground one pixel covers) and
  the haze are computed once; a frame is an affine map of those coordinates into each texture band
  (``cv2.addWeighted``) and one ``cv2.remap`` per band, restricted to the rows where that band is visible.
  The band weights follow the footprint, which is the mip-mapping a GPU does per pixel, fixed per pixel here.
- Every object face is a planar quad, and the image of a textured plane is a homography of its texture
  (one ``cv2.warpPerspective`` over the face's bounding box). Its inverse depth is affine in (u, v), so the
  depth test against a z-buffer (initialised with the ground's constant depth) costs two array operations.
  Occlusion between faces and with the ground is therefore per pixel and exact, and the left and right
  images are two projections of the same geometry: stereo matching on them gives the true depth.

Exposure noise is drawn from a bank of pre-drawn Gaussian fields at a per-frame random offset (drawing
600 k normals a frame would cost more than the rest of the frame); the offsets are seeded per frame, so a
frame's noise is a function of ``(noise_seed, frame_key)`` alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.camera.rig import StereoRig, body_from_camera, camera_from_world
from services.camera.world import GroundLayer, World

HAZE_LENGTH_M = 350.0  # visibility of a clear day: 80 m away, 20 % of the contrast is lost
NOISE_BANK = 8
NOISE_PAD_PX = 64


def _fade(s: np.ndarray, full_below: float, zero_above: float) -> np.ndarray:
    return np.clip((zero_above - s) / (zero_above - full_below), 0.0, 1.0).astype(np.float32)


@dataclass
class _LayerRows:
    """Where one ground layer is drawn in one camera: row segments per mip level, and its weight."""

    # (first row, end row, level, weight of level + 1 per row or None), rows relative to the ground
    segments: tuple[tuple[int, int, int, np.ndarray | None], ...]
    first_row: int
    weight: np.ndarray | None  # (rows from first_row, width) fade of an additive layer; None for the base


@dataclass
class _View:
    """What never changes for one camera of the rig: ground coordinates, depth, mip rows, haze, sky."""

    row0: int  # first row with ground below the horizon
    gx: np.ndarray  # body-frame ground x of each pixel of rows row0.., m (float32)
    gy: np.ndarray
    layers: tuple[_LayerRows, ...]
    keep: np.ndarray  # 1 - haze over the ground rows
    haze_sky: np.ndarray  # haze * sky grey over the ground rows
    background: np.ndarray  # uint8 sky image (ground rows overwritten per frame)
    inv_depth: np.ndarray  # float32 1/z of the ground (0 for sky), the z-buffer's initial value


def _layer_rows(layer: GroundLayer, foot: np.ndarray) -> _LayerRows:
    """Mip level per row from the row's median footprint (a GPU picks per pixel; rows vary little).

    Where the continuous level is more than halfway to the next, the next level is blended in (trilinear
    filtering over half of each octave): a hard level change per row would draw a horizontal seam.
    """
    n = foot.shape[0]
    weight = None
    first = 0
    if layer.fade_m is not None:
        w = _fade(foot, *layer.fade_m)
        shows = np.flatnonzero((w > 0).any(axis=1))
        first = int(shows[0]) if shows.size else n
        weight = np.ascontiguousarray(w[first:])
    finite = np.where(np.isfinite(foot), foot, np.nan)
    with np.errstate(all="ignore"):
        s_row = np.nanmedian(finite, axis=1)
    s_row = np.where(np.isfinite(s_row), s_row, 1e9)
    top = len(layer.levels) - 1
    lf = np.clip(np.log2(np.maximum(s_row / layer.texel_m, 1.0)), 0, top)
    level = np.minimum(np.floor(lf), top).astype(int)
    blend = np.clip(2.0 * (lf - level) - 1.0, 0.0, 1.0)
    blend[level == top] = 0.0
    segments: list[tuple[int, int, int, np.ndarray | None]] = []
    r = first
    while r < n:
        end = r + 1
        key = (level[r], blend[r] > 0)
        while end < n and (level[end], blend[end] > 0) == key:
            end += 1
        w_next = blend[r:end, None].astype(np.float32) if key[1] else None
        segments.append((r, end, int(level[r]), w_next))
        r = end
    return _LayerRows(tuple(segments), first, weight)


def _make_view(rig: StereoRig, world: World, right: bool) -> _View:
    T = body_from_camera(rig, right)
    R, c = T[:3, :3], T[:3, 3]
    u = (np.arange(rig.width_px) - rig.cx_px) / rig.fx_px
    v = (np.arange(rig.height_px) - rig.cy_px) / rig.fy_px
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)
    d = rays @ R.T  # body-frame direction of each pixel's ray (camera z = 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 2] < -1e-9, -c[2] / d[..., 2], np.inf)  # camera depth of the ground hit
    ground = t < rig.far_m
    rows = np.flatnonzero(ground.any(axis=1))
    row0 = int(rows[0]) if rows.size else rig.height_px
    t = np.where(ground, t, rig.far_m)
    gx = (c[0] + t * d[..., 0]).astype(np.float32)
    gy = (c[1] + t * d[..., 1]).astype(np.float32)
    # Footprint: the square root of the ground area one pixel covers (its two ground-step lengths).
    du = np.hypot(np.gradient(gx, axis=1), np.gradient(gy, axis=1))
    dv = np.hypot(np.gradient(gx, axis=0), np.gradient(gy, axis=0))
    foot = np.where(ground, np.sqrt(du * dv), np.inf)
    haze = np.where(ground, 1.0 - np.exp(-t / HAZE_LENGTH_M), 1.0)
    # Far ground fades fully into the horizon haze instead of ending at an edge.
    haze = np.maximum(haze, np.clip((t - 0.6 * rig.far_m) / (0.4 * rig.far_m), 0.0, 1.0))
    elev = np.degrees(np.arcsin(np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), -1.0, 1.0)))
    sky = world.sky_horizon_grey + (world.sky_zenith_grey - world.sky_horizon_grey) * np.clip(
        elev / 45.0, 0, 1
    )
    g = slice(row0, None)
    inv_depth = np.where(ground, 1.0 / np.where(ground, t, 1.0), 0.0).astype(np.float32)
    return _View(
        row0=row0,
        gx=np.ascontiguousarray(gx[g]),
        gy=np.ascontiguousarray(gy[g]),
        layers=tuple(_layer_rows(layer, foot[g]) for layer in world.ground),
        keep=(1.0 - haze[g]).astype(np.float32),
        haze_sky=(haze * sky)[g].astype(np.float32),
        background=np.clip(sky, 0, 255).astype(np.uint8),
        inv_depth=inv_depth,
    )


class StereoRenderer:
    """Renders (left, right) uint8 grey images of ``world`` seen by ``rig`` from a planar robot pose.

    Deterministic: the images are a function of the world, the rig, the pose, ``noise_seed`` and the
    frame key alone. Not thread-safe (it reuses buffers); one renderer per thread.
    """

    def __init__(self, world: World, rig: StereoRig | None = None, noise_seed: int = 0) -> None:
        self.world = world
        self.rig = rig or StereoRig()
        self.noise_seed = noise_seed
        self._views = (_make_view(self.rig, world, False), _make_view(self.rig, world, True))
        self._K = self.rig.K
        rng = np.random.default_rng([noise_seed, 7])
        shape = (self.rig.height_px + NOISE_PAD_PX, self.rig.width_px + NOISE_PAD_PX)
        # Positive and negative parts as uint8, so adding noise is two saturating uint8 operations.
        bank = np.rint(rng.standard_normal((NOISE_BANK, *shape)) * self.rig.noise_sigma_grey)
        self._noise_pos = np.clip(bank, 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(-bank, 0, 255).astype(np.uint8)
        self._cols = np.arange(self.rig.width_px, dtype=np.float32)
        self._rows = np.arange(self.rig.height_px, dtype=np.float32)
        # Per texture: level-0 size, level count and every level's (h, w), for the batched mip choice.
        n_lev = max((len(t.levels) for t in world.textures), default=1)
        self._tex_levels = np.array([len(t.levels) for t in world.textures] or [1], dtype=np.int64)
        self._tex_shape = np.ones((max(len(world.textures), 1), n_lev, 2), dtype=np.int64)
        for i, t in enumerate(world.textures):
            for j, lev in enumerate(t.levels):
                self._tex_shape[i, j] = lev.shape
        self._tex_max0 = self._tex_shape[:, 0].max(axis=1).astype(float)
        # Frustum half-widths in normalized coordinates, one pixel of margin.
        r = self.rig
        self._tan = (
            (-r.cx_px - 1.0) / r.fx_px,
            (r.width_px - r.cx_px) / r.fx_px,
            (-r.cy_px - 1.0) / r.fy_px,
            (r.height_px - r.cy_px) / r.fy_px,
        )

    # -- ground ------------------------------------------------------------------------------------

    def _band(
        self,
        view: _View,
        rows: slice,
        tex: np.ndarray,
        texel_m: float,
        level: int,
        c: float,
        s: float,
        x0: float,
        y0: float,
    ) -> np.ndarray:
        gx, gy = view.gx[rows], view.gy[rows]
        # Texel-centre convention: world coordinate w lies at level-0 index w / texel - 0.5, and pyrDown
        # puts level-k texel i at level-0 index 2^k i, so at level-k index (w / texel - 0.5) / 2^k.
        k = 2.0**level
        t = texel_m * k
        mx = cv2.addWeighted(gx, c / t, gy, -s / t, x0 / t - 0.5 / k)
        my = cv2.addWeighted(gx, s / t, gy, c / t, y0 / t - 0.5 / k)
        return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    def _ground(self, view: _View, x_m: float, y_m: float, theta_rad: float) -> np.ndarray:
        c, s = math.cos(theta_rad), math.sin(theta_rad)
        out = np.empty((view.gx.shape[0], self.rig.width_px), np.float32)
        for layer, rows in zip(self.world.ground, view.layers, strict=True):
            if layer.origin_m is not None:
                x0, y0 = x_m - layer.origin_m[0], y_m - layer.origin_m[1]
            else:
                # A periodic tile: reduce the offset first so float32 texel indices stay precise.
                x0, y0 = x_m % layer.period_m, y_m % layer.period_m
            for r0, r1, level, w_next in rows.segments:
                band = self._band(
                    view, slice(r0, r1), layer.levels[level], layer.texel_m, level, c, s, x0, y0
                )
                if w_next is not None:
                    nxt = self._band(
                        view, slice(r0, r1), layer.levels[level + 1], layer.texel_m, level + 1, c, s, x0, y0
                    )
                    band += w_next * (nxt - band)
                if rows.weight is None:
                    out[r0:r1] = band
                else:
                    out[r0:r1] += rows.weight[r0 - rows.first_row : r1 - rows.first_row] * band
        np.multiply(out, view.keep, out=out)
        np.add(out, view.haze_sky, out=out)
        return out

    # -- objects -----------------------------------------------------------------------------------

    def _visible_quads(self, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the quads that face the camera and meet the view frustum, and their camera corners."""
        q = self.world.quads @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        if q.shape[0] == 0:
            return np.zeros(0, dtype=np.int64), q
        # Outward normal (down x right of the texture); the camera is at the origin, so a face is seen
        # from its front when the normal points back towards the origin.
        n = np.cross(q[:, 3] - q[:, 0], q[:, 1] - q[:, 0])
        facing = np.einsum("ij,ij->i", n, q[:, 0]) < 0.0
        x, y, z = q[..., 0], q[..., 1], q[..., 2]
        near = self.rig.near_m
        lo_x, hi_x, lo_y, hi_y = self._tan
        zc = np.maximum(z, near)
        inside = (
            (z > near).any(axis=1)
            & (z < self.rig.far_m).any(axis=1)
            & ~(x < lo_x * zc).all(axis=1)
            & ~(x > hi_x * zc).all(axis=1)
            & ~(y < lo_y * zc).all(axis=1)
            & ~(y > hi_y * zc).all(axis=1)
        )
        return np.flatnonzero(facing & inside), q

    @staticmethod
    def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
        """Sutherland-Hodgman clip of a camera-frame polygon to z >= near."""
        out = []
        for i in range(len(poly)):
            a, b = poly[i], poly[(i + 1) % len(poly)]
            ina, inb = a[2] >= near, b[2] >= near
            if ina:
                out.append(a)
            if ina != inb:
                t = (near - a[2]) / (b[2] - a[2])
                out.append(a + t * (b - a))
        return np.array(out)

    def _draw_quads(self, img: np.ndarray, zbuf: np.ndarray, q: np.ndarray, index: np.ndarray) -> None:
        """Draw the quads ``index`` (camera-frame corners ``q``): per-quad set-up is batched in numpy, so
        the loop is only the OpenCV warp, the polygon mask and the depth test."""
        rig, K, w = self.rig, self._K, self.world
        near = rig.near_m
        q = q[index]
        whole = (q[..., 2] >= near).all(axis=1)
        for j in np.flatnonzero(~whole):  # crossing the near plane: rare, clipped one by one
            self._draw_clipped(img, zbuf, q[j], int(index[j]))
        q, index = q[whole], index[whole]
        if q.shape[0] == 0:
            return
        uv = np.empty(q.shape[:2] + (2,))
        uv[..., 0] = rig.fx_px * q[..., 0] / q[..., 2] + rig.cx_px
        uv[..., 1] = rig.fy_px * q[..., 1] / q[..., 2] + rig.cy_px
        x0 = np.maximum(np.floor(uv[..., 0].min(axis=1)), 0).astype(np.int64)
        y0 = np.maximum(np.floor(uv[..., 1].min(axis=1)), 0).astype(np.int64)
        x1 = np.minimum(np.ceil(uv[..., 0].max(axis=1)) + 1, rig.width_px).astype(np.int64)
        y1 = np.minimum(np.ceil(uv[..., 1].max(axis=1)) + 1, rig.height_px).astype(np.int64)
        keep = (x1 > x0) & (y1 > y0)
        q, index, uv, x0, y0, x1, y1 = q[keep], index[keep], uv[keep], x0[keep], y0[keep], x1[keep], y1[keep]
        if q.shape[0] == 0:
            return
        tex = w.quad_texture[index]
        # Mip level: level-0 texels per pixel along the face's longest on-screen extent.
        span = np.maximum.reduce(
            [
                np.linalg.norm(uv[:, 1] - uv[:, 0], axis=1),
                np.ptp(uv[..., 0], axis=1),
                np.ptp(uv[..., 1], axis=1),
                np.ones(len(q)),
            ]
        )
        ratio = np.maximum(self._tex_max0[tex] / span, 1.0)
        level = np.minimum(np.floor(np.log2(ratio)).astype(np.int64), self._tex_levels[tex] - 1)
        tw = self._tex_shape[tex, 0, 1].astype(float)
        th = self._tex_shape[tex, 0, 0].astype(float)
        k = (2.0**level)[:, None]
        U, V, P0 = q[:, 1] - q[:, 0], q[:, 3] - q[:, 0], q[:, 0]
        # Level-0 texel (i, j) has its centre at (i + 1/2, j + 1/2) / (tw, th) of the face, and pyrDown puts
        # level-k texel (i, j) where level-0 texel (2^k i, 2^k j) is: (i, j, 1) -> face point is affine.
        A = np.empty((len(q), 3, 3))
        A[:, :, 0] = k * U / tw[:, None]
        A[:, :, 1] = k * V / th[:, None]
        A[:, :, 2] = P0 + 0.5 * U / tw[:, None] + 0.5 * V / th[:, None]
        H = K @ A
        H[:, 0] -= x0[:, None] * H[:, 2]
        H[:, 1] -= y0[:, None] * H[:, 2]
        H_inv = np.linalg.inv(H)
        n = np.cross(U, V)
        d = np.einsum("ij,ij->i", n, P0)
        a, b = n[:, 0] / (rig.fx_px * d), n[:, 1] / (rig.fy_px * d)
        c = (n[:, 2] - n[:, 0] * rig.cx_px / rig.fx_px - n[:, 1] * rig.cy_px / rig.fy_px) / d
        haze = 1.0 - np.exp(-q[..., 2].mean(axis=1) / HAZE_LENGTH_M)
        alpha = w.quad_shade[index] * (1.0 - haze)
        beta = haze * w.sky_horizon_grey
        pts_all = np.round((uv - np.stack([x0, y0], axis=1)[:, None, :]) * 16.0).astype(np.int32)
        us, vs = self._cols, self._rows
        for i in range(len(q)):
            bx0, by0, bx1, by1 = int(x0[i]), int(y0[i]), int(x1[i]), int(y1[i])
            size = (bx1 - bx0, by1 - by0)
            warped = cv2.warpPerspective(
                w.textures[int(tex[i])].levels[int(level[i])],
                H_inv[i],
                size,
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            inv_z = (a[i] * us[bx0:bx1])[None, :] + (b[i] * vs[by0:by1] + c[i])[:, None]
            mask = np.zeros((size[1], size[0]), np.uint8)
            cv2.fillConvexPoly(mask, pts_all[i], 1, cv2.LINE_8, 4)
            z_roi = zbuf[by0:by1, bx0:bx1]
            m = (inv_z > z_roi) & mask.view(bool)
            np.copyto(z_roi, inv_z, where=m)
            shaded = cv2.convertScaleAbs(warped, alpha=float(alpha[i]), beta=float(beta[i]))
            np.copyto(img[by0:by1, bx0:bx1], shaded, where=m)

    def _draw_clipped(self, img: np.ndarray, zbuf: np.ndarray, q: np.ndarray, index: int) -> None:
        """One quad that crosses the near plane: its clipped polygon masks the homography of the whole."""
        rig, K = self.rig, self._K
        poly = self._clip_near(q, rig.near_m)
        if len(poly) < 3:
            return
        uv = np.empty((len(poly), 2))
        uv[:, 0] = rig.fx_px * poly[:, 0] / poly[:, 2] + rig.cx_px
        uv[:, 1] = rig.fy_px * poly[:, 1] / poly[:, 2] + rig.cy_px
        x0 = max(int(math.floor(uv[:, 0].min())), 0)
        y0 = max(int(math.floor(uv[:, 1].min())), 0)
        x1 = min(int(math.ceil(uv[:, 0].max())) + 1, rig.width_px)
        y1 = min(int(math.ceil(uv[:, 1].max())) + 1, rig.height_px)
        if x1 <= x0 or y1 <= y0:
            return
        w = self.world
        image = w.textures[int(w.quad_texture[index])].levels[0]  # seen from this close: full resolution
        th, tw = image.shape
        U, V, P0 = q[1] - q[0], q[3] - q[0], q[0]
        A = np.column_stack((U / tw, V / th, P0 + 0.5 * U / tw + 0.5 * V / th))
        H = K @ A
        H[0] -= x0 * H[2]
        H[1] -= y0 * H[2]
        bw, bh = x1 - x0, y1 - y0
        warped = cv2.warpPerspective(
            image,
            np.linalg.inv(H),
            (bw, bh),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        n = np.cross(U, V)
        d = float(n @ P0)
        a, b = n[0] / (rig.fx_px * d), n[1] / (rig.fy_px * d)
        c = (n[2] - n[0] * rig.cx_px / rig.fx_px - n[1] * rig.cy_px / rig.fy_px) / d
        inv_z = (a * self._cols[x0:x1])[None, :] + (b * self._rows[y0:y1] + c)[:, None]
        mask = np.zeros((bh, bw), np.uint8)
        cv2.fillConvexPoly(mask, np.round((uv - (x0, y0)) * 16.0).astype(np.int32), 1, cv2.LINE_8, 4)
        z_roi = zbuf[y0:y1, x0:x1]
        m = (inv_z > z_roi) & mask.view(bool)
        np.copyto(z_roi, inv_z, where=m)
        shaded = cv2.convertScaleAbs(warped, alpha=float(w.quad_shade[index]), beta=0.0)
        np.copyto(img[y0:y1, x0:x1], shaded, where=m)

    # -- frames ------------------------------------------------------------------------------------

    def render_view(
        self, x_m: float, y_m: float, theta_rad: float, right: bool = False, noise_key: int | None = 0
    ) -> np.ndarray:
        """One camera's uint8 image; ``noise_key`` None renders without exposure noise."""
        view = self._views[1 if right else 0]
        img = view.background.copy()
        ground = self._ground(view, x_m, y_m, theta_rad)
        img[view.row0 :] = cv2.convertScaleAbs(ground)  # grey levels are >= 0: abs is a no-op, it saturates
        zbuf = view.inv_depth.copy()
        cam_from_world = camera_from_world(self.rig, x_m, y_m, theta_rad, right)
        visible, q = self._visible_quads(cam_from_world)
        self._draw_quads(img, zbuf, q, visible)
        if noise_key is not None:
            self._add_noise(img, noise_key, 1 if right else 0)
        return img

    def _add_noise(self, img: np.ndarray, noise_key: int, camera: int) -> None:
        rng = np.random.default_rng([self.noise_seed, noise_key & 0xFFFFFFFFFFFF, camera])
        k, dy, dx = rng.integers(NOISE_BANK), rng.integers(NOISE_PAD_PX), rng.integers(NOISE_PAD_PX)
        h, w = img.shape
        cv2.add(img, self._noise_pos[k, dy : dy + h, dx : dx + w], dst=img)
        cv2.subtract(img, self._noise_neg[k, dy : dy + h, dx : dx + w], dst=img)

    def render(
        self, x_m: float, y_m: float, theta_rad: float, noise_key: int | None = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """The (left, right) pair from the robot pose (x, y, theta) in the world."""
        return (
            self.render_view(x_m, y_m, theta_rad, False, noise_key),
            self.render_view(x_m, y_m, theta_rad, True, noise_key),
        )
