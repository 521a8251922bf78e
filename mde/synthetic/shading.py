"""Procedural textures (anchored in world / box coordinates), shading, and lidar reflectance."""

from __future__ import annotations

import numpy as np

from .scene import CAR_BODY, CAR_CABIN, CROWN, FACADE, GROUND, LANE_W, POLE, ROOF_BOX, SIDEWALK, SKY, TRUNK, FrameScene

_NORMALS = np.array([[-1, 0, 0], [0, -1, 0], [0, 0, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                    dtype=np.float64)


def _hash(ix: np.ndarray, iy: np.ndarray, salt) -> np.ndarray:
    """Integer lattice hash → float32 in [0, 1)."""
    h = (ix.astype(np.uint32) * np.uint32(0x8DA6B343)) ^ (iy.astype(np.uint32) * np.uint32(0xD8163841))
    if isinstance(salt, (int, np.integer)):
        salt = np.uint32(int(salt) & 0xFFFFFFFF)
    h ^= np.asarray(salt).astype(np.uint32)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def cell_noise(a, b, cell: float, salt) -> np.ndarray:
    return _hash(np.floor(a / cell).astype(np.int64), np.floor(b / cell).astype(np.int64), salt)


def value_noise(a, b, cell: float, salt) -> np.ndarray:
    fa, fb = a / cell, b / cell
    ia, ib = np.floor(fa), np.floor(fb)
    wa = (fa - ia).astype(np.float32)
    wb = (fb - ib).astype(np.float32)
    wa = wa * wa * (3 - 2 * wa)
    wb = wb * wb * (3 - 2 * wb)
    ia = ia.astype(np.int64)
    ib = ib.astype(np.int64)
    n00 = _hash(ia, ib, salt)
    n10 = _hash(ia + 1, ib, salt)
    n01 = _hash(ia, ib + 1, salt)
    n11 = _hash(ia + 1, ib + 1, salt)
    return (n00 * (1 - wa) + n10 * wa) * (1 - wb) + (n01 * (1 - wa) + n11 * wa) * wb


def _frac(x):
    return x - np.floor(x)


def surface(scene: FrameScene, p_local: np.ndarray, obj: np.ndarray):
    """Albedo (N, 3) float32, face (N,) and material (N,) for hit points.

    ``p_local``: hit points in the frame's velodyne coordinates; ``obj`` ≥ 0 or GROUND.
    ``face`` is 0..5 for box faces (see ``_NORMALS``) and 6 for the road plane (normal +z).
    """
    n = len(obj)
    alb = np.empty((n, 3), dtype=np.float32)
    face = np.full(n, 6, dtype=np.int64)
    mat = np.zeros(n, dtype=np.int16)
    drive = scene.drive
    p_local = p_local.astype(np.float32, copy=False)
    gi = np.flatnonzero(obj == GROUND)
    if len(gi):
        pg = p_local[gi]
        alb[gi] = _road(drive, pg[:, 0] + np.float32(scene.x_ego), pg[:, 1])
    bi = np.flatnonzero(obj >= 0)
    if len(bi):
        ob = obj[bi]
        pb = p_local[bi]
        lo, hi = scene.lo32[ob], scene.hi32[ob]
        fb = _box_faces(pb, lo, hi)
        face[bi] = fb
        mb = scene.mat[ob]
        mat[bi] = mb
        q = pb - lo  # box-local coordinates, origin at the lo corner
        xw = pb[:, 0] + np.float32(scene.x_ego)
        alb[bi] = _boxes(scene, ob, fb, mb, q, hi - lo, xw, pb)
    return alb, face, mat


def _box_faces(p, lo, hi):
    dlo = np.abs(p - lo)
    dhi = np.abs(p - hi)
    near_hi = dhi < dlo
    dist = np.where(near_hi, dhi, dlo)
    axis = np.where(dist[:, 1] < dist[:, 0], 1, 0)
    best = np.minimum(dist[:, 0], dist[:, 1])
    axis = np.where(dist[:, 2] < best, 2, axis)
    return axis + 3 * near_hi[np.arange(len(axis)), axis]


def _road(drive, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    salt = drive.salt
    x32 = x.astype(np.float32)
    y32 = y.astype(np.float32)
    tone = (drive.asphalt + 0.10 * (value_noise(x, y, 1.7, salt) - 0.5)
            + 0.07 * (value_noise(x, y, 0.23, salt + 1) - 0.5)
            + 0.05 * (cell_noise(x, y, 0.04, salt + 2) - 0.5)).astype(np.float32)
    half = np.float32(0.075)
    mark = np.abs(y32 - np.float32(drive.y_right_edge + 0.2)) < half  # solid edge lines
    mark |= np.abs(y32 - np.float32(drive.y_left_edge - 0.2)) < half
    # centre line: double solid when either side has two lanes, else dashed
    dashed = _frac(x / 9.0) < 0.33
    on_centre = np.abs(y32 - np.float32(drive.y_centre)) < half
    if drive.lanes_same == 2 or drive.lanes_opp == 2:
        mark |= on_centre | (np.abs(y32 - np.float32(drive.y_centre - 0.25)) < half)
    else:
        mark |= on_centre & dashed
    for k in range(1, drive.lanes_same):  # dashed lines between lanes of one direction
        mark |= (np.abs(y32 - np.float32(-LANE_W / 2 + k * LANE_W)) < half) & dashed
    for k in range(1, drive.lanes_opp):
        mark |= (np.abs(y32 - np.float32(drive.y_centre + k * LANE_W)) < half) & dashed
    # parking-bay ticks
    mark |= ((y32 < drive.y_right_edge) | (y32 > drive.y_left_edge)) & (_frac(x32 / 5.5) < 0.02)
    mi = np.flatnonzero(mark)
    if len(mi):
        tone[mi] = np.float32(0.66) + np.float32(0.22) * value_noise(x[mi], y[mi], 0.5, salt + 3)
    alb = np.empty((len(x), 3), dtype=np.float32)
    alb[:, 0] = tone
    alb[:, 1] = tone
    alb[:, 2] = tone * np.float32(1.03)
    alb[mi, 2] = tone[mi]
    return alb


def _boxes(scene, ob, face, mat, q, size, xw, pb) -> np.ndarray:
    """Albedo of box hits; ``q`` box-local, ``xw`` world x, ``pb`` frame-local points."""
    alb = scene.colour[ob]  # a fresh (N, 3) float32 copy
    salt_all = scene.salt
    axis = face % 3

    def sel(code):
        return np.flatnonzero(mat == code)

    def plane(i):
        """In-face coordinates (a: horizontal along the face, h: up / second axis)."""
        ax, qi = axis[i], q[i]
        a = np.where(ax == 0, qi[:, 1], qi[:, 0])
        h = np.where(ax == 2, qi[:, 1], qi[:, 2])
        return ax, qi, a, h

    i = sel(SIDEWALK)
    if len(i):
        ax = axis[i]
        x, y = xw[i], pb[i, 1]
        salt = salt_all[ob[i]]
        tone = (0.88 + 0.18 * value_noise(x, y, 0.35, salt)
                + 0.08 * (cell_noise(x, y, 0.05, salt + 7) - 0.5)).astype(np.float32)
        tile = (_frac(x / 0.6) < 0.05) | (_frac(y / 0.6) < 0.05)
        tone[tile] *= np.float32(0.78)
        c = alb[i] * tone[:, None]
        c[ax != 2] = np.float32(0.66)  # kerb stone
        alb[i] = c

    i = sel(FACADE)
    if len(i):
        ax, qi, a, h = plane(i)
        oi = ob[i]
        salt = salt_all[oi]
        par = scene.par[oi].astype(np.float32)
        floor_h, pitch, wfrac, off = par[:, 0], par[:, 1], par[:, 2], par[:, 3]
        fx = _frac((a + off) / pitch)
        fz = _frac(h / floor_h)
        front = ax == 1
        storey = np.floor(h / floor_h)
        win = (front & (storey >= 1) & (np.abs(fx - 0.5) < wfrac / 2) & (fz > 0.32) & (fz < 0.82))
        win |= front & (storey == 0) & (fz > 0.1) & (fz < 0.75) & (fx > 0.1) & (fx < 0.9)
        tone = (0.86 + 0.22 * value_noise(a, h, 0.35, salt)
                + 0.10 * (cell_noise(a, h, 0.05, salt + 7) - 0.5)).astype(np.float32)
        tone[(fz < 0.06) & (ax != 2)] *= np.float32(0.72)  # cornice between storeys
        tone[ax == 2] = np.float32(0.45)  # roof
        c = alb[i] * tone[:, None]
        wi = np.flatnonzero(win)
        if len(wi):
            wid = _hash(np.floor((a[wi] + off[wi]) / pitch[wi]).astype(np.int64),
                        storey[wi].astype(np.int64), salt[wi] + 11)
            c[wi, 0] = 0.10 + 0.10 * wid
            c[wi, 1] = 0.13 + 0.10 * wid
            c[wi, 2] = 0.17 + 0.12 * wid
        alb[i] = c

    i = sel(ROOF_BOX)
    if len(i):
        ax, qi, a, h = plane(i)
        alb[i] *= (0.7 + 0.3 * value_noise(a, h, 0.35, salt_all[ob[i]]))[:, None]

    i = sel(CAR_BODY)
    if len(i):
        ax, qi, a, h = plane(i)
        oi = ob[i]
        sz = size[i]
        rx = qi[:, 0] / sz[:, 0]
        ry = qi[:, 1] / sz[:, 1]
        rz = qi[:, 2] / sz[:, 2]
        c = alb[i] * (0.92 + 0.1 * value_noise(a, h, 0.35, salt_all[oi]))[:, None]
        ends = ax == 0
        lamp = ends & (rz > 0.55) & (rz < 0.85) & ((ry < 0.22) | (ry > 0.78))
        rear = face[i] == 0  # the -x face: what a follower sees
        c[lamp & rear] = np.array([0.75, 0.08, 0.06], dtype=np.float32)
        c[lamp & ~rear] = np.array([0.95, 0.93, 0.85], dtype=np.float32)
        c[ends & (rz < 0.35)] *= np.float32(0.35)  # bumper / grille
        wheel = (ax == 1) & (qi[:, 2] < 0.55) & (((rx > 0.12) & (rx < 0.3)) | ((rx > 0.7) & (rx < 0.88)))
        c[wheel] = np.float32(0.05)
        alb[i] = c

    i = sel(CAR_CABIN)
    if len(i):
        ax, qi, a, h = plane(i)
        sz = size[i]
        ra = np.where(ax == 0, qi[:, 1] / sz[:, 1], qi[:, 0] / sz[:, 0])
        rh = qi[:, 2] / sz[:, 2]
        glass = np.flatnonzero((ax != 2) & (ra > 0.08) & (ra < 0.92) & (rh < 0.88))
        if len(glass):
            c = alb[i]
            c[glass] = (np.float32(0.07) + np.float32(0.06) * value_noise(
                a[glass], h[glass], 0.35, salt_all[ob[i[glass]]]))[:, None]
            alb[i] = c

    i = sel(POLE)
    if len(i):
        ax, qi, a, h = plane(i)
        alb[i] *= (0.85 + 0.25 * value_noise(a, h, 0.35, salt_all[ob[i]]))[:, None]
    i = sel(TRUNK)
    if len(i):
        ax, qi, a, h = plane(i)
        alb[i] *= (0.7 + 0.5 * cell_noise(a, h, 0.08, salt_all[ob[i]]))[:, None]
    i = sel(CROWN)
    if len(i):
        ax, qi, a, h = plane(i)
        salt = salt_all[ob[i]]
        leaf = cell_noise(xw[i] + pb[i, 1], pb[i, 2], 0.12, salt)
        blob = value_noise(a, h, 0.6, salt + 5)
        alb[i] *= (0.45 + 0.55 * leaf + 0.4 * blob)[:, None]
    np.clip(alb, 0.0, 1.0, out=alb)
    return alb


def sky_colour(drive, d: np.ndarray) -> np.ndarray:
    """(N, 3) sky colour for view directions d (velodyne frame)."""
    el = d[:, 2] / np.linalg.norm(d, axis=1)
    w = np.clip(el / 0.45, 0.0, 1.0)[:, None]
    return ((1 - w) * drive.sky_horizon + w * drive.sky_zenith).astype(np.float32)


def shade_camera(scene: FrameScene, rays, t: np.ndarray, obj: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 (H, W, 3) of one camera given its ray-cast result."""
    drive = scene.drive
    H, W = t.shape
    d = rays.d32
    tf = t.reshape(-1)
    of = obj.reshape(-1)
    out = np.empty((H * W, 3), dtype=np.float32)
    si = np.flatnonzero(of == SKY)
    out[si] = sky_colour(drive, d[si])
    hi = np.flatnonzero(of != SKY)
    th = tf[hi].astype(np.float32)
    p = rays.origin.astype(np.float32) + th[:, None] * d[hi]
    alb, face, _ = surface(scene, p, of[hi])
    normals = np.vstack([_NORMALS, [[0.0, 0.0, 1.0]]])
    light = (0.42 + 0.10 * normals[:, 2] + 0.62 * np.maximum(normals @ drive.sun, 0.0))
    light = (light * drive.exposure).astype(np.float32)
    col = alb * light[face][:, None]
    dist = th * rays.length[hi]
    fog = 1.0 - np.exp(-dist / np.float32(drive.fog_dist))
    col += fog[:, None] * (drive.sky_horizon.astype(np.float32) * np.float32(drive.exposure) - col)
    out[hi] = col
    out[si] *= np.float32(drive.exposure)
    img = out.reshape(H, W, 3)
    img *= np.float32(255.0)
    # sensor noise: uniform, ±3.5 grey levels (σ ≈ 2); integers are much cheaper than normals
    img += rng.integers(0, 8, (H, W, 3), dtype=np.uint8).astype(np.float32) * np.float32(7 / 7.5)
    img -= np.float32(3.5 * 7 / 7.5 - 0.5)
    np.clip(img, 0.0, 255.0, out=img)
    return img.astype(np.uint8)


_REFLECTIVITY = {0: 1.0, SIDEWALK: 0.9, FACADE: 0.8, CAR_BODY: 1.2, CAR_CABIN: 0.4, POLE: 1.0,
                 TRUNK: 0.8, CROWN: 0.7, ROOF_BOX: 0.8}


def reflectance(scene: FrameScene, p: np.ndarray, obj: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    alb, _, mat = surface(scene, p, obj)
    lum = alb @ np.array([0.3, 0.59, 0.11], dtype=np.float32)
    k = np.ones(len(mat), dtype=np.float32)
    for m, f in _REFLECTIVITY.items():
        k[mat == m] = f
    r = 0.04 + 0.75 * lum * k + rng.normal(0.0, 0.02, len(mat)).astype(np.float32)
    return np.round(np.clip(r, 0.0, 0.99), 2).astype(np.float32)
