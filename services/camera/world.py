"""A deterministic, seeded 3D field world per terrain: textured ground, scattered boxes, sky.

The ground is the plane z = 0 with two mip-mapped texture layers; the renderer picks, row by row, the
level whose texel matches what one pixel covers there (see :mod:`services.camera.render`):

- the site layer: a non-repeating texture of the whole site, 0.10 m texels over 204.8 m (2048^2), wrapped
  beyond; wavelengths from 0.2 m (aggregate clusters, soil clods) to tens of metres (wear, patches,
  moisture);
- the detail layer: a periodic zero-mean tile, 1 cm texels over 20.48 m (2048^2), added where a pixel covers
  less than 12 cm (within about 12 m): clumps and small patches at 2-10 cm, grain, stones and pebbles at 1-4
  cm. Where the tile could be seen to repeat, its detail is too fine to resolve.

Structure is a list of planar textured quads (boxes without bottoms, some tilted and sunk into the ground
as rocks), placed by rejection sampling outside a keep-out rectangle around the goal area and at most
``max_range_m`` from it. Asphalt is a yard (containers, bollards, light poles, concrete blocks, sheds and
buildings); soft soil is a field (rocks, bushes, trees, fence posts, a few barns). Every texture and
position comes from ``numpy.random.default_rng(seed)``: same terrain and seed, identical world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.experiments.sequences import FIELD
from shared.settings import TERRAINS

SITE_TEXEL_M = 0.10
SITE_SIZE_PX = 2048
DETAIL_TEXEL_M = 0.01
DETAIL_SIZE_PX = 2048
SUN_DIR = np.array([-0.45, -0.55, 0.70]) / np.linalg.norm([-0.45, -0.55, 0.70])  # towards the sun


@dataclass(frozen=True)
class KeepOut:
    """An axis-aligned world rectangle (m) that no structure may enter: the goal area plus a margin."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x_min + self.x_max) / 2.0, (self.y_min + self.y_max) / 2.0)

    def distance(self, x: float, y: float) -> float:
        """Distance of (x, y) from the rectangle, 0 inside."""
        dx = max(self.x_min - x, 0.0, x - self.x_max)
        dy = max(self.y_min - y, 0.0, y - self.y_max)
        return math.hypot(dx, dy)


def default_keep_out(margin_m: float = 4.0) -> KeepOut:
    """Both field sequences of the paper (tables 7 and 8) and their safe sites, plus ``margin_m``.

    The margin holds the robot's footprint (3 m wide, the camera 1 m ahead of the body centre) and its
    turns in place at the goals clear of any structure.
    """
    pts = [g for seq in FIELD.values() for g in (*seq.goals, seq.safe_site)]
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    return KeepOut(min(xs) - margin_m, max(xs) + margin_m, min(ys) - margin_m, max(ys) + margin_m)


@dataclass(frozen=True)
class Texture:
    """A grey texture with its mip pyramid (level 0 first, each level half the size)."""

    levels: tuple[np.ndarray, ...]

    @classmethod
    def of(cls, image: np.ndarray, min_size: int = 8) -> Texture:
        levels: list[np.ndarray] = [np.ascontiguousarray(image, dtype=np.uint8)]
        while min(levels[-1].shape) >= 2 * min_size:
            levels.append(cv2.pyrDown(levels[-1]))
        return cls(tuple(levels))


def _pyramid(image: np.ndarray, periodic: bool, min_size: int = 64) -> tuple[np.ndarray, ...]:
    """Mip levels of a float32 texture; a periodic one is wrapped before each blur so it stays seamless."""
    levels: list[np.ndarray] = [np.ascontiguousarray(image, dtype=np.float32)]
    pad = 8
    while min(levels[-1].shape) >= 2 * min_size:
        src = levels[-1]
        if periodic:
            down = cv2.pyrDown(np.pad(src, pad, mode="wrap"))
            levels.append(np.ascontiguousarray(down[pad // 2 : -pad // 2, pad // 2 : -pad // 2]))
        else:
            levels.append(cv2.pyrDown(src))
    return tuple(levels)


@dataclass(frozen=True, eq=False)
class GroundLayer:
    """A mip-mapped ground texture: level k has texels of ``texel_m * 2**k``.

    ``origin_m`` anchors texel (0, 0) of a site layer in the world (None: a periodic tile, anchored
    anywhere). ``fade_m``: an additive detail layer shows fully where a pixel covers less than
    ``fade_m[0]`` of ground and not at all beyond ``fade_m[1]``; None for the base layer, which is drawn
    everywhere.
    """

    texel_m: float
    levels: tuple[np.ndarray, ...]
    origin_m: tuple[float, float] | None = None
    fade_m: tuple[float, float] | None = None

    @property
    def period_m(self) -> float:
        return self.levels[0].shape[0] * self.texel_m


@dataclass(frozen=True, eq=False)
class World:
    """Ground textures, the quads of every object, and the sky of one seeded site."""

    terrain: str
    seed: int
    keep_out: KeepOut
    ground: tuple[GroundLayer, ...]  # the base (site) layer first, then additive detail
    quads: np.ndarray  # (N, 4, 3) world corners: top-left, top-right, bottom-right, bottom-left
    quad_texture: np.ndarray  # (N,) index into ``textures``
    quad_shade: np.ndarray  # (N,) brightness factor from the sun
    textures: tuple[Texture, ...]
    sky_zenith_grey: float
    sky_horizon_grey: float
    objects: tuple[tuple[str, float, float, float], ...] = field(default=())  # (kind, x, y, radius)

    @property
    def n_quads(self) -> int:
        return int(self.quads.shape[0])


# --- textures -------------------------------------------------------------------------------------


def _spectral_noise(
    rng: np.random.Generator, size: int, lo_px: float, hi_px: float, beta: float
) -> np.ndarray:
    """Periodic noise of unit std with power ~ f^-beta between wavelengths ``lo_px`` and ``hi_px``."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2.0)
    amp *= (f >= 1.0 / hi_px) & (f <= 1.0 / lo_px)
    amp[0, 0] = 0.0
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    out = np.fft.irfft2(spec, s=(size, size))
    std = float(out.std())
    return (out / std if std > 0 else out).astype(np.float32)


def _blobs(
    rng: np.random.Generator,
    size: int,
    count: int,
    radius_px: tuple[float, float],
    value: tuple[float, float],
    wrap: bool,
) -> np.ndarray:
    """``count`` filled ellipses of random size, angle and signed value; periodic when ``wrap``."""
    canvas = np.zeros((size, size), np.float32)
    xs, ys = rng.uniform(0, size, count), rng.uniform(0, size, count)
    ra = rng.uniform(*radius_px, count)
    rb = ra * rng.uniform(0.5, 1.0, count)
    angles = rng.uniform(0, 180, count)
    values = rng.uniform(*value, count) * rng.choice([-1.0, 1.0], count)
    offsets = [(0, 0)]
    if wrap:
        offsets = [(dx, dy) for dx in (-size, 0, size) for dy in (-size, 0, size)]
    for x, y, a, b, ang, val in zip(xs, ys, ra, rb, angles, values, strict=True):
        for dx, dy in offsets:
            cx, cy = x + dx, y + dy
            if -a <= cx < size + a and -a <= cy < size + a:
                cv2.ellipse(
                    canvas,
                    (round(cx * 16), round(cy * 16)),
                    (round(a * 16), round(b * 16)),
                    float(ang),
                    0,
                    360,
                    float(val),
                    -1,
                    cv2.LINE_AA,
                    4,
                )
    return canvas


def _ground(terrain: str, rng: np.random.Generator, origin_m: tuple[float, float]) -> tuple[GroundLayer, ...]:
    """The site and detail layers of a terrain."""
    n = SITE_SIZE_PX
    m = DETAIL_SIZE_PX
    if terrain == "asphalt":
        # Weathered asphalt: mid grey, large light/dark wear patches, aggregate clusters, tar seams.
        site = 92.0 + 10.0 * _spectral_noise(rng, n, 40, 600, 2.2) + 10.0 * _spectral_noise(rng, n, 2, 8, 0.0)
        site += _blobs(rng, n, 2500, (2, 9), (10, 22), wrap=True)  # oil stains and patched holes
        site += _blobs(rng, n, 12000, (1.2, 3.5), (14, 30), wrap=True)  # ravelled spots, tar drops
        seams = np.zeros((n, n), np.float32)
        for _ in range(60):  # sealed cracks: dark polylines a few cm wide
            pts = np.cumsum(rng.normal(0, 6, (12, 2)), axis=0) + rng.uniform(0, n, 2)
            cv2.polylines(seams, [np.round(pts).astype(np.int32)], False, -28.0, 1, cv2.LINE_AA)
        site += seams
        medium = 9.0 * _spectral_noise(rng, m // 2, 2, 5, 0.0)  # 2 cm texels: clusters, small patches
        medium += _blobs(rng, m // 2, 9000, (1.0, 2.5), (8, 22), wrap=True)
        fine = 14.0 * _spectral_noise(rng, m, 2, 8, 0.0)
        fine += _blobs(rng, m, 30000, (0.8, 2.2), (20, 45), wrap=True)  # stones of the aggregate
    elif terrain == "soft":
        # Loose soil: brown-grey with moist dark patches, clods, tyre ruts and pale dry crusts.
        site = 112.0 + 14.0 * _spectral_noise(rng, n, 30, 800, 2.4)
        site += 11.0 * _spectral_noise(rng, n, 2, 8, 0.3)
        site += _blobs(rng, n, 6000, (1.5, 6), (12, 30), wrap=True)  # clods, dry crusts, puddle marks
        site += _blobs(rng, n, 12000, (1.2, 3.5), (14, 30), wrap=True)  # stones, tufts, hoof prints
        medium = 12.0 * _spectral_noise(rng, m // 2, 2, 6, 0.5)  # clods and tufts
        medium += _blobs(rng, m // 2, 10000, (1.0, 3.0), (12, 30), wrap=True)
        fine = 18.0 * _spectral_noise(rng, m, 3, 30, 1.0)
        fine += _blobs(rng, m, 14000, (1.0, 4.0), (25, 55), wrap=True)  # pebbles and crumbs
    else:
        raise ValueError(f"unknown terrain {terrain!r} (expected one of {', '.join(TERRAINS)})")
    site = np.clip(site, 10, 245).astype(np.float32)
    detail = fine + cv2.resize(medium, (m, m), interpolation=cv2.INTER_LINEAR)
    detail = (detail - detail.mean()).astype(np.float32)
    return (
        GroundLayer(SITE_TEXEL_M, _pyramid(site, periodic=False), origin_m=origin_m),
        GroundLayer(DETAIL_TEXEL_M, _pyramid(detail, periodic=True), fade_m=(0.06, 0.12)),
    )


def _texture(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A grey texture for one object class, rich in corners at the scale the object is seen."""
    if kind == "container":  # corrugated steel, rust, stencils, door bars: 6 m x 2.6 m
        w, h = 512, 224
        base = rng.uniform(70, 170)
        ribs = 18.0 * np.sin(np.arange(w) * 2 * np.pi / 7.0)[None, :].repeat(h, 0)
        img = base + ribs + 12.0 * _spectral_noise(rng, 512, 3, 120, 1.5)[:h, :w]
        img += _blobs(rng, 512, 120, (2, 8), (20, 50), wrap=False)[:h, :w]  # rust and dents
        for _ in range(rng.integers(3, 7)):  # stencil blocks of text and logos
            x0, y0 = int(rng.integers(10, w - 80)), int(rng.integers(10, h - 40))
            for k in range(int(rng.integers(3, 8))):
                cv2.rectangle(
                    img,
                    (x0 + 9 * k, y0),
                    (x0 + 9 * k + 6, y0 + 12),
                    float(base + 70 - 140 * (base > 120)),
                    -1,
                )
        for x in (int(w * 0.2), int(w * 0.8)):
            cv2.line(img, (x, 0), (x, h), float(base - 50), 3)
    elif kind == "building":  # walls with windows, doors and panels: 12-20 m faces
        w, h = 512, 256
        base = rng.uniform(100, 190)
        img = base + 10.0 * _spectral_noise(rng, 512, 2, 200, 1.5)[:h, :w]
        cols, rows = int(rng.integers(6, 12)), int(rng.integers(2, 4))
        for i in range(cols):
            for j in range(rows):
                if rng.uniform() < 0.85:
                    x0 = int((i + 0.25) * w / cols)
                    y0 = int((j + 0.25) * h / rows)
                    cv2.rectangle(
                        img,
                        (x0, y0),
                        (x0 + int(0.5 * w / cols), y0 + int(0.45 * h / rows)),
                        float(rng.uniform(20, 70)),
                        -1,
                    )
    elif kind in ("rock", "block"):  # granite / concrete: mottled with cracks
        w = h = 256
        img = rng.uniform(90, 160) + 25.0 * _spectral_noise(rng, 256, 2, 80, 1.4)
        img += _blobs(rng, 256, 160, (1, 5), (25, 60), wrap=False)
        for _ in range(6):
            pts = np.cumsum(rng.normal(0, 10, (8, 2)), axis=0) + rng.uniform(0, 256, 2)
            cv2.polylines(img, [np.round(pts).astype(np.int32)], False, 30.0, 1, cv2.LINE_AA)
    elif kind in ("bush", "canopy"):  # foliage: many small leaves of every shade
        w = h = 256
        img = 60.0 + 10.0 * _spectral_noise(rng, 256, 4, 100, 1.0)
        img += np.abs(_blobs(rng, 256, 2500, (1.5, 5), (20, 70), wrap=False))
    elif kind in ("post", "trunk"):  # wood or painted steel with bands and grain
        w, h = 32, 256
        img = rng.uniform(50, 200) + 14.0 * _spectral_noise(rng, 256, 2, 60, 1.0)[:h, :w]
        for _ in range(int(rng.integers(2, 5))):
            y0 = int(rng.integers(0, h - 20))
            img[y0 : y0 + int(rng.integers(6, 20))] += rng.choice([-60.0, 60.0])
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    return np.clip(img, 5, 250).astype(np.uint8)


# --- geometry -------------------------------------------------------------------------------------


def _box_quads(
    centre: tuple[float, float, float],
    size: tuple[float, float, float],
    yaw: float,
    tilt: tuple[float, float] = (0, 0),
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 5 faces (no bottom) of a box as (corners (4, 3), outward normal), corners TL, TR, BR, BL."""
    lx, ly, lz = (s / 2.0 for s in size)
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    ca, sa = math.cos(tilt[0]), math.sin(tilt[0])
    cb, sb = math.cos(tilt[1]), math.sin(tilt[1])
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    R = rz @ ry @ rx
    corner = {
        (i, j, k): R @ np.array([i * lx, j * ly, k * lz]) + np.asarray(centre)
        for i in (-1, 1)
        for j in (-1, 1)
        for k in (-1, 1)
    }
    faces = [  # seen from outside: top-left, top-right, bottom-right, bottom-left
        ((1, -1, 1), (1, 1, 1), (1, 1, -1), (1, -1, -1)),  # +x
        ((-1, 1, 1), (-1, -1, 1), (-1, -1, -1), (-1, 1, -1)),  # -x
        ((1, 1, 1), (-1, 1, 1), (-1, 1, -1), (1, 1, -1)),  # +y
        ((-1, -1, 1), (1, -1, 1), (1, -1, -1), (-1, -1, -1)),  # -y
        ((-1, -1, 1), (-1, 1, 1), (1, 1, 1), (1, -1, 1)),  # top
    ]
    out = []
    for f in faces:
        q = np.array([corner[k] for k in f])
        n = np.cross(q[3] - q[0], q[1] - q[0])  # down x right: out of the face, towards its viewer
        out.append((q, n / np.linalg.norm(n)))
    return out


# (kind, texture kind, count, size ranges (l, w, h) in m, sunk fraction, tilt)
_LAYOUT: dict[str, tuple[tuple[str, str, int, tuple[tuple[float, float], ...], float, float], ...]] = {
    "asphalt": (
        ("container", "container", 22, ((6.06, 6.06), (2.44, 2.44), (2.59, 2.59)), 0.0, 0.0),
        ("building", "building", 10, ((10.0, 24.0), (8.0, 16.0), (5.0, 12.0)), 0.0, 0.0),
        ("bollard", "post", 36, ((0.2, 0.3), (0.2, 0.3), (1.0, 1.4)), 0.0, 0.0),
        ("light_pole", "post", 10, ((0.25, 0.3), (0.25, 0.3), (6.0, 9.0)), 0.0, 0.0),
        ("block", "block", 30, ((0.8, 2.4), (0.6, 1.2), (0.6, 0.9)), 0.0, 0.0),
    ),
    "soft": (
        ("rock", "rock", 60, ((0.4, 1.8), (0.4, 1.4), (0.3, 1.2)), 0.35, 0.25),
        ("bush", "bush", 34, ((1.0, 2.5), (1.0, 2.5), (0.8, 1.8)), 0.05, 0.0),
        ("tree", "trunk", 14, ((0.35, 0.5), (0.35, 0.5), (3.0, 5.0)), 0.0, 0.0),
        ("fence_post", "post", 30, ((0.12, 0.15), (0.12, 0.15), (1.1, 1.5)), 0.0, 0.0),
        ("barn", "building", 5, ((10.0, 20.0), (8.0, 14.0), (5.0, 9.0)), 0.0, 0.0),
    ),
}
TEXTURE_VARIANTS = 6


def build_world(
    terrain: str, seed: int = 0, keep_out: KeepOut | None = None, max_range_m: float = 80.0
) -> World:
    """The seeded world of ``terrain``: same arguments, identical world (textures and geometry)."""
    if terrain not in TERRAINS:
        raise ValueError(f"unknown terrain {terrain!r} (expected one of {', '.join(TERRAINS)})")
    keep_out = keep_out or default_keep_out()
    rng = np.random.default_rng([seed, TERRAINS.index(terrain)])
    cx, cy = keep_out.centre
    half_m = SITE_SIZE_PX * SITE_TEXEL_M / 2.0
    ground = _ground(terrain, rng, (cx - half_m, cy - half_m))

    textures: list[Texture] = []
    tex_index: dict[str, list[int]] = {}
    for kind in sorted({t for layout in _LAYOUT[terrain] for t in (layout[1],)} | {"canopy"}):
        tex_index[kind] = []
        for _ in range(TEXTURE_VARIANTS):
            tex_index[kind].append(len(textures))
            textures.append(Texture.of(_texture(kind, rng)))

    quads: list[np.ndarray] = []
    quad_tex: list[int] = []
    shade: list[float] = []
    placed: list[tuple[str, float, float, float]] = []

    def add_box(
        centre: tuple[float, float, float],
        size: tuple[float, float, float],
        yaw: float,
        tilt: tuple[float, float],
        tex_kind: str,
    ) -> None:
        variant = tex_index[tex_kind][int(rng.integers(TEXTURE_VARIANTS))]
        for q, n in _box_quads(centre, size, yaw, tilt):
            quads.append(q)
            quad_tex.append(variant)
            shade.append(0.55 + 0.45 * max(0.0, float(n @ SUN_DIR)))

    for kind, tex_kind, count, ranges, sunk, tilt_max in _LAYOUT[terrain]:
        for _ in range(count):
            lo, hi = np.array(ranges).T
            sx, sy, sz = (float(v) for v in rng.uniform(lo, hi))
            size = (sx, sy, sz)
            radius = 0.5 * math.hypot(size[0], size[1])
            for _attempt in range(200):
                # Denser near the goal area, where features at 2-20 m matter most: distance from the
                # keep-out edge is drawn with a density falling off over ~25 m.
                d_edge = radius + 0.5 + min(float(rng.exponential(25.0)), max_range_m)
                ang = float(rng.uniform(0, 2 * math.pi))
                half = max(keep_out.x_max - keep_out.x_min, keep_out.y_max - keep_out.y_min) / 2.0
                x, y = cx + (half + d_edge) * math.cos(ang), cy + (half + d_edge) * math.sin(ang)
                if keep_out.distance(x, y) < radius + 0.5 or keep_out.distance(x, y) > max_range_m:
                    continue
                if any(math.hypot(x - px, y - py) < radius + pr + 1.0 for _, px, py, pr in placed):
                    continue
                break
            else:
                continue  # no room: the site is full for this class
            yaw = float(rng.uniform(0, math.pi))
            tilt = (float(rng.uniform(-tilt_max, tilt_max)), float(rng.uniform(-tilt_max, tilt_max)))
            z = size[2] / 2.0 - sunk * size[2]
            add_box((x, y, z), size, yaw, tilt, tex_kind)
            if kind == "tree":  # a canopy on the trunk
                canopy = float(rng.uniform(2.5, 4.5))
                add_box((x, y, size[2] + canopy * 0.4), (canopy, canopy, canopy * 0.8), yaw, (0, 0), "canopy")
                radius = max(radius, canopy / 2.0)
            placed.append((kind, x, y, radius))

    return World(
        terrain=terrain,
        seed=seed,
        keep_out=keep_out,
        ground=ground,
        quads=np.array(quads, dtype=np.float64).reshape(-1, 4, 3),
        quad_texture=np.array(quad_tex, dtype=np.int32),
        quad_shade=np.array(shade, dtype=np.float32),
        textures=tuple(textures),
        sky_zenith_grey=150.0 if terrain == "asphalt" else 160.0,
        sky_horizon_grey=215.0 if terrain == "asphalt" else 205.0,
        objects=tuple(placed),
    )
