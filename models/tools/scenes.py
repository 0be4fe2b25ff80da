"""Synthetic depth images as a D435-like camera sees them, in network units.

Why: the DeepSHAP reference and the golden test inputs must look like what the firmware
feeds the network (a ground plane, near obstacles, no-return holes), not white noise —
max-pool decisions, ReLU patterns and the many exact ties of a real scene are what the
Rust implementation has to get right.

Geometry: pinhole camera, 87 x 58 deg field of view sampled on 100 x 80 pixels (pixel
centres), camera frame x right / y down / z forward. Depth is the z-depth (distance along
the optical axis) as the D435's z16 stream gives it. Network units: ``1 - min(d, 10)/10``
(near = 1, far = 0), no return = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

H = 80
W = 100
HFOV_DEG = 87.0
VFOV_DEG = 58.0
DEPTH_MAX_M = 10.0
#: Flight height of the reference image (m above ground).
REFERENCE_HEIGHT_M = 2.0


def rays(pitch_down_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pixel ray (x, y, z) in the level world frame, scaled so camera-z = 1.

    A point at ray parameter t then has camera z-depth t.
    """
    fx = (W / 2) / math.tan(math.radians(HFOV_DEG / 2))
    fy = (H / 2) / math.tan(math.radians(VFOV_DEG / 2))
    u = (np.arange(W) + 0.5 - W / 2) / fx
    v = (np.arange(H) + 0.5 - H / 2) / fy
    xc, yc = np.meshgrid(u, v)  # [H, W]
    zc = np.ones_like(xc)
    th = math.radians(pitch_down_deg)
    # camera pitched nose-down by th: rotate about the x axis into the level frame.
    yw = yc * math.cos(th) + zc * math.sin(th)
    zw = -yc * math.sin(th) + zc * math.cos(th)
    return xc, yw, zw


def to_network(depth_m: np.ndarray, quantise_mm: bool = False) -> np.ndarray:
    """z-depth in metres (inf / nan / 0 = no return) -> float32 network units, near = 1."""
    d = np.array(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0.0)
    if quantise_mm:
        d = np.round(d * 1000.0) / 1000.0
        valid &= d > 0
    x = 1.0 - np.minimum(d, DEPTH_MAX_M) / DEPTH_MAX_M
    return np.where(valid, x, 0.0).astype(np.float32)


def ground_depth(height_m: float, pitch_down_deg: float = 0.0) -> np.ndarray:
    """z-depth of a flat ground ``height_m`` below the camera; inf above the horizon."""
    _, yw, _ = rays(pitch_down_deg)
    with np.errstate(divide="ignore"):
        t = np.where(yw > 1e-12, height_m / np.where(yw > 1e-12, yw, 1.0), np.inf)
    return t


def reference_depth(height_m: float = REFERENCE_HEIGHT_M) -> np.ndarray:
    """The DeepSHAP reference: level camera at the flight height, ground only, [80,100] f32."""
    return to_network(ground_depth(height_m))


@dataclass
class Scene:
    """A camera pose and obstacles; :meth:`depth_m` ray-casts them with the ground."""

    height_m: float = REFERENCE_HEIGHT_M
    pitch_down_deg: float = 0.0
    #: vertical boxes: (x_left, x_right, z_front, top_above_ground) in the level frame, m.
    boxes: list[tuple[float, float, float, float]] = field(default_factory=list)
    #: vertical cylinders (trunks, pillars): (x, z, radius, top_above_ground), m.
    cylinders: list[tuple[float, float, float, float]] = field(default_factory=list)
    #: spheres (stones, bushes): (x, y_above_ground, z, radius), m.
    spheres: list[tuple[float, float, float, float]] = field(default_factory=list)

    def depth_m(self) -> np.ndarray:
        xr, yr, zr = rays(self.pitch_down_deg)
        h = self.height_m
        t = ground_depth(h, self.pitch_down_deg)
        for x0, x1, zf, top in self.boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                tb = zf / zr
            xs, ys = tb * xr, tb * yr
            hit = (zr > 0) & (xs >= x0) & (xs <= x1) & (ys <= h) & (ys >= h - top)
            t = np.where(hit & (tb < t), tb, t)
        for cx, cz, r, top in self.cylinders:
            # |(t xr - cx, t zr - cz)| = r in the horizontal plane
            a = xr**2 + zr**2
            b = -2 * (xr * cx + zr * cz)
            c = cx**2 + cz**2 - r**2
            disc = b**2 - 4 * a * c
            with np.errstate(invalid="ignore"):
                tc = (-b - np.sqrt(disc)) / (2 * a)
            ys = tc * yr
            hit = (disc >= 0) & (tc > 0) & (ys <= h) & (ys >= h - top)
            t = np.where(hit & (tc < t), tc, t)
        for cx, cy_up, cz, r in self.spheres:
            cy = h - cy_up  # y is down; ground at y = h
            a = xr**2 + yr**2 + zr**2
            b = -2 * (xr * cx + yr * cy + zr * cz)
            c = cx**2 + cy**2 + cz**2 - r**2
            disc = b**2 - 4 * a * c
            with np.errstate(invalid="ignore"):
                ts = (-b - np.sqrt(disc)) / (2 * a)
            hit = (disc >= 0) & (ts > 0)
            t = np.where(hit & (ts < t), ts, t)
        return t


def smooth_field(rng: np.random.Generator, amplitude: float, n_waves: int = 4) -> np.ndarray:
    """A low-frequency field [80,100] (a few random sinusoids): smooth surface relief."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    f = np.zeros((H, W))
    for _ in range(n_waves):
        ky, kx = rng.uniform(-0.15, 0.15, size=2)
        f += np.sin(kx * xx + ky * yy + rng.uniform(0, 2 * np.pi))
    return amplitude * f / n_waves


def holes(rng: np.random.Generator, n: int, max_radius: float = 6.0) -> np.ndarray:
    """A boolean mask [80,100] of ``n`` elliptic no-return patches (reflections, edges)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    mask = np.zeros((H, W), dtype=bool)
    for _ in range(n):
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        ry, rx = rng.uniform(1.0, max_radius, size=2)
        mask |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
    return mask
