"""Vectorised ray casting against the road plane and axis-aligned boxes.

Every sensor's rays form a 2-D grid (camera: rows × columns; lidar: beams × azimuth steps). For each
box the grid cells whose rays can reach it form a rectangle (the box's projected bounding box for a
camera, its azimuth/elevation extent for the lidar), so the slab test runs on array slices only:
no per-pixel Python loops, and the work is about the total screen area of the boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import calib
from .scene import GROUND, GROUND_Z, SKY, FrameScene

NEAR = 0.3  # camera near plane (m); nothing in the scene comes this close to a camera
GROUND_MAX_DEPTH = 1000.0  # the road ends here (beyond: sky), keeps depths finite

# Lidar (Velodyne HDL-64E-like)
N_BEAMS = 64
N_AZIMUTH = 2000
ELEV_MIN_DEG = -24.8
ELEV_MAX_DEG = 2.0
MAX_RANGE = 120.0

_EDGES = np.array([(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit])


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(M, 8, 3); corner k takes hi on axis i where bit i of k is set."""
    k = np.arange(8)
    sel = np.stack([(k >> i) & 1 for i in range(3)], axis=1).astype(bool)  # (8, 3)
    return np.where(sel[None], hi[:, None, :], lo[:, None, :])


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    d = np.where(np.abs(d) < 1e-12, np.copysign(1e-12, d), d)
    return 1.0 / d


def _slab(o: np.ndarray, lo: np.ndarray, hi: np.ndarray, ix, iy, iz):
    """Entry distance of rays o + t·d into box [lo, hi]; inf where missed or origin inside."""
    a = (lo[0] - o[0]) * ix
    b = (hi[0] - o[0]) * ix
    tn = np.minimum(a, b)
    tf = np.maximum(a, b)
    a = (lo[1] - o[1]) * iy
    b = (hi[1] - o[1]) * iy
    np.maximum(tn, np.minimum(a, b), out=tn)
    np.minimum(tf, np.maximum(a, b), out=tf)
    a = (lo[2] - o[2]) * iz
    b = (hi[2] - o[2]) * iz
    np.maximum(tn, np.minimum(a, b), out=tn)
    np.minimum(tf, np.maximum(a, b), out=tf)
    tn[(tn > tf) | (tn <= 0.0)] = np.inf
    return tn


def _update(t_best: np.ndarray, obj: np.ndarray, tn: np.ndarray, idx: int) -> None:
    closer = tn < t_best
    t_best[closer] = tn[closer]
    obj[closer] = idx


@dataclass
class CameraRays:
    """Per-camera constant ray grid: pixel (row j, column i) is the ray through (u, v) = (i+1, j+1).

    The +1 matches SPEC §2.3's ``round(u) − 1``: a lidar point lands on pixel i exactly when its
    projection rounds to i + 1, so image, dense depth and projected lidar all agree. Directions are
    in velodyne coordinates and scaled so that the ray parameter t *is* the camera-z depth.
    """

    geo: calib.CameraGeometry
    origin: np.ndarray  # (3,) camera centre, velodyne frame
    d: np.ndarray  # (H, W, 3)
    ix: np.ndarray  # (H, W) 1/d_x
    iy: np.ndarray
    iz: np.ndarray
    t_ground: np.ndarray  # (H, W) camera z of the road plane (inf where not hit)
    length: np.ndarray  # (H·W,) float32 |d|: metres of range per metre of camera z
    d32: np.ndarray  # (H·W, 3) float32 copy of d, for shading

    @classmethod
    def build(cls, cam: int) -> "CameraRays":
        geo = calib.camera_geometry(cam)
        H, W = calib.HEIGHT, calib.WIDTH
        u, v = np.meshgrid(np.arange(W, dtype=np.float64) + 1.0, np.arange(H, dtype=np.float64) + 1.0)
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)  # (H, W, 3)
        d_cam = pix @ np.linalg.inv(geo.K).T  # z component == 1
        d = d_cam @ geo.A_inv.T
        origin = geo.centre
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(d[..., 2] < 0, (GROUND_Z - origin[2]) / d[..., 2], np.inf)
        tg[tg > GROUND_MAX_DEPTH] = np.inf
        inv = _safe_inverse(d)
        return cls(geo=geo, origin=origin, d=d, ix=np.ascontiguousarray(inv[..., 0]),
                   iy=np.ascontiguousarray(inv[..., 1]), iz=np.ascontiguousarray(inv[..., 2]),
                   t_ground=tg, length=np.linalg.norm(d, axis=-1).reshape(-1).astype(np.float32),
                   d32=d.reshape(-1, 3).astype(np.float32))

    def pixel_rects(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(M, 4) int rows/cols [j0, j1, i0, i1) of the pixels whose rays can hit each box."""
        H, W = calib.HEIGHT, calib.WIDTH
        geo = self.geo
        X = _box_corners(lo, hi) @ geo.A.T + geo.b  # (M, 8, 3) camera coordinates
        z = X[..., 2]
        Xa, Xb = X[:, _EDGES[:, 0]], X[:, _EDGES[:, 1]]
        za, zb = z[:, _EDGES[:, 0]], z[:, _EDGES[:, 1]]
        cross = (za - NEAR) * (zb - NEAR) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, (NEAR - za) / (zb - za), 0.0)
        Xe = Xa + s[..., None] * (Xb - Xa)
        P = np.concatenate([X, Xe], axis=1)  # (M, 20, 3)
        valid = np.concatenate([z >= NEAR, cross], axis=1)
        Z = np.where(valid, P[..., 2], 1.0)
        uvw = P @ geo.K.T
        u = uvw[..., 0] / Z
        v = uvw[..., 1] / Z
        umin = np.where(valid, u, np.inf).min(axis=1)
        umax = np.where(valid, u, -np.inf).max(axis=1)
        vmin = np.where(valid, v, np.inf).min(axis=1)
        vmax = np.where(valid, v, -np.inf).max(axis=1)
        any_valid = valid.any(axis=1)
        rects = np.zeros((len(lo), 4), dtype=np.int64)
        with np.errstate(invalid="ignore"):
            rects[:, 0] = np.clip(np.floor(np.nan_to_num(vmin - 1.0, posinf=H, neginf=-1)) - 1, 0, H)
            rects[:, 1] = np.clip(np.ceil(np.nan_to_num(vmax - 1.0, posinf=H, neginf=-1)) + 2, 0, H)
            rects[:, 2] = np.clip(np.floor(np.nan_to_num(umin - 1.0, posinf=W, neginf=-1)) - 1, 0, W)
            rects[:, 3] = np.clip(np.ceil(np.nan_to_num(umax - 1.0, posinf=W, neginf=-1)) + 2, 0, W)
        rects[~any_valid] = 0
        return rects

    def cast(self, scene: FrameScene) -> tuple[np.ndarray, np.ndarray]:
        """Camera-z depth (inf = sky) and object id (SKY, GROUND or box index) per pixel."""
        t = self.t_ground.copy()
        obj = np.where(np.isfinite(t), GROUND, SKY).astype(np.int32)
        o = self.origin
        rects = self.pixel_rects(scene.lo, scene.hi)
        for k in range(len(scene.lo)):
            j0, j1, i0, i1 = rects[k]
            if j1 <= j0 or i1 <= i0:
                continue
            sl = (slice(j0, j1), slice(i0, i1))
            tn = _slab(o, scene.lo[k], scene.hi[k], self.ix[sl], self.iy[sl], self.iz[sl])
            _update(t[sl], obj[sl], tn, k)
        return t, obj


@dataclass
class LidarRays:
    """64 beams × 2000 azimuth steps; column j points at az0 + phase + j·step (radians)."""

    elev: np.ndarray  # (64,) radians, ascending
    az0: float  # azimuth of column 0 (before the per-scan phase)
    step: float

    @classmethod
    def build(cls) -> "LidarRays":
        elev = np.deg2rad(np.linspace(ELEV_MIN_DEG, ELEV_MAX_DEG, N_BEAMS))
        step = 2 * np.pi / N_AZIMUTH
        az0 = -np.pi + step / 2
        return cls(elev=elev, az0=az0, step=step)

    def directions(self, phase: float) -> np.ndarray:
        az = self.az0 + phase + self.step * np.arange(N_AZIMUTH)
        ce = np.cos(self.elev)[:, None]
        return np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None],
                         np.broadcast_to(np.sin(self.elev)[:, None], (N_BEAMS, N_AZIMUTH))], axis=-1)

    def cast(self, scene: FrameScene, phase: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Range (inf = no return within MAX_RANGE), object id and ray directions, each (64, N)."""
        d = self.directions(phase)
        inv = _safe_inverse(d)
        ix, iy, iz = (np.ascontiguousarray(inv[..., a]) for a in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d[..., 2] < 0, GROUND_Z / d[..., 2], np.inf)
        obj = np.where(np.isfinite(t), GROUND, SKY).astype(np.int32)
        lo, hi = scene.lo, scene.hi
        # distance from the origin to each footprint, and to its farthest corner
        dx = np.maximum(np.maximum(lo[:, 0], -hi[:, 0]), 0.0)
        dy = np.maximum(np.maximum(lo[:, 1], -hi[:, 1]), 0.0)
        dmin = np.hypot(dx, dy)
        cx = np.stack([lo[:, 0], hi[:, 0], hi[:, 0], lo[:, 0]], axis=1)
        cy = np.stack([lo[:, 1], lo[:, 1], hi[:, 1], hi[:, 1]], axis=1)
        dmax = np.hypot(cx, cy).max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            emax = np.where(hi[:, 2] >= 0, np.arctan2(hi[:, 2], dmin), np.arctan2(hi[:, 2], dmax))
            emin = np.where(lo[:, 2] >= 0, np.arctan2(lo[:, 2], dmax), np.arctan2(lo[:, 2], dmin))
        eps = 1e-9
        k0 = np.searchsorted(self.elev, emin - eps, side="left")
        k1 = np.searchsorted(self.elev, emax + eps, side="right")
        ac = np.arctan2((lo[:, 1] + hi[:, 1]) / 2, (lo[:, 0] + hi[:, 0]) / 2)
        rel = np.arctan2(cy, cx) - ac[:, None]
        rel = (rel + np.pi) % (2 * np.pi) - np.pi
        base = self.az0 + phase
        j0 = np.floor((ac + rel.min(axis=1) - base) / self.step).astype(np.int64) - 1
        j1 = np.ceil((ac + rel.max(axis=1) - base) / self.step).astype(np.int64) + 2  # exclusive
        N = N_AZIMUTH
        for k in range(len(lo)):
            if dmin[k] > MAX_RANGE or k1[k] <= k0[k]:
                continue
            if dmin[k] == 0.0 or j1[k] - j0[k] >= N:
                spans = [(0, N)]
            else:
                a, b = int(j0[k]) % N, int(j1[k]) % N
                spans = [(a, b)] if a < b else [(a, N), (0, b)]
            for a, b in spans:
                sl = (slice(int(k0[k]), int(k1[k])), slice(a, b))
                tn = _slab(np.zeros(3), lo[k], hi[k], ix[sl], iy[sl], iz[sl])
                _update(t[sl], obj[sl], tn, k)
        miss = t > MAX_RANGE
        t[miss] = np.inf
        obj[miss] = SKY
        return t, obj, d
