"""Procedural street scenes: a flat road plus axis-aligned boxes (buildings, cars, poles, trees).

Coordinates are the velodyne frame of frame 0 ("world"): x forward along the road, y left, z up,
the road plane at z = -1.73 (the lidar sits 1.73 m above it). The car drives along +x at a constant
per-drive speed, so frame f's velodyne frame is the world shifted by (speed·f, 0, 0).

The scene is generated lazily in 40 m blocks, each from its own seed, so a drive's content does not
depend on how many frames (or drives) are generated: extending a world keeps earlier frames intact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GROUND_Z = -1.73
LANE_W = 3.5
BLOCK_LEN = 40.0

# View window around the car (metres along x); the camera sees far ahead, the lidar 120 m round.
BEHIND = 130.0
AHEAD = 320.0

# Materials
SIDEWALK, FACADE, CAR_BODY, CAR_CABIN, POLE, TRUNK, CROWN, ROOF_BOX = range(1, 9)
GROUND = -2  # object id of the road plane in hit maps
SKY = -1  # object id of "no hit"

_PALETTE_WALL = np.array([
    [0.72, 0.66, 0.58], [0.62, 0.55, 0.48], [0.80, 0.76, 0.68], [0.55, 0.42, 0.36],
    [0.68, 0.70, 0.72], [0.78, 0.70, 0.52], [0.50, 0.52, 0.55], [0.84, 0.82, 0.78],
    [0.60, 0.38, 0.30], [0.70, 0.62, 0.70],
])
_PALETTE_CAR = np.array([
    [0.80, 0.80, 0.82], [0.12, 0.12, 0.14], [0.55, 0.05, 0.05], [0.10, 0.18, 0.45],
    [0.45, 0.47, 0.50], [0.90, 0.90, 0.88], [0.15, 0.30, 0.18], [0.70, 0.55, 0.20],
    [0.30, 0.30, 0.33], [0.60, 0.65, 0.75],
])


def _seq(*ints: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(i) for i in ints]))


@dataclass
class Boxes:
    """A growable list of boxes with per-box material and texture parameters."""

    lo: list[list[float]] = field(default_factory=list)
    hi: list[list[float]] = field(default_factory=list)
    mat: list[int] = field(default_factory=list)
    colour: list[list[float]] = field(default_factory=list)
    salt: list[int] = field(default_factory=list)
    par: list[list[float]] = field(default_factory=list)
    vx: list[float] = field(default_factory=list)  # metres per frame along x

    def add(self, lo, hi, mat, colour, salt, par=(0.0, 0.0, 0.0, 0.0), vx=0.0) -> None:
        self.lo.append([float(v) for v in lo])
        self.hi.append([float(v) for v in hi])
        self.mat.append(int(mat))
        self.colour.append([float(v) for v in colour])
        self.salt.append(int(salt) & 0xFFFFFFFF)
        self.par.append([float(v) for v in par])
        self.vx.append(float(vx))


@dataclass
class FrameScene:
    """The boxes relevant to one frame, in that frame's velodyne coordinates."""

    x_ego: float  # world x of this frame's velodyne origin (add it to get world coordinates)
    lo: np.ndarray  # (M, 3) float64
    hi: np.ndarray  # (M, 3)
    lo_world: np.ndarray  # (M, 3): lo in world coordinates (texture anchor)
    mat: np.ndarray  # (M,) int16
    colour: np.ndarray  # (M, 3) float32
    salt: np.ndarray  # (M,) uint32
    par: np.ndarray  # (M, 4) float64
    drive: "DriveScene"
    lo32: np.ndarray = field(init=False)  # float32 copies for shading
    hi32: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.lo32 = self.lo.astype(np.float32)
        self.hi32 = self.hi.astype(np.float32)


class DriveScene:
    """One drive's street layout; boxes are produced per 40 m block on demand."""

    def __init__(self, seed: int, drive_index: int) -> None:
        self.seed = int(seed)
        self.drive_index = int(drive_index)
        rng = _seq(self.seed, self.drive_index, 0)
        self.speed = float(rng.uniform(0.85, 1.15))  # metres per frame (10 Hz)
        self.lanes_same = int(rng.integers(1, 3))
        self.lanes_opp = int(rng.integers(1, 3))
        self.park_w = float(rng.uniform(2.1, 2.6))
        # Ego drives in the rightmost lane, centred on y = 0.
        self.y_centre = -LANE_W / 2 + self.lanes_same * LANE_W  # centre line
        self.y_right_edge = -LANE_W / 2
        self.y_left_edge = self.y_centre + self.lanes_opp * LANE_W
        self.curb_r = self.y_right_edge - self.park_w
        self.curb_l = self.y_left_edge + self.park_w
        self.sidewalk_r = float(rng.uniform(2.0, 4.5))
        self.sidewalk_l = float(rng.uniform(2.0, 4.5))
        self.setback_max = float(rng.uniform(0.5, 5.0))
        lo_h = float(rng.uniform(5.0, 10.0))
        self.height_range = (lo_h, lo_h + float(rng.uniform(4.0, 14.0)))
        self.park_density = float(rng.uniform(0.35, 0.85))
        self.tree_prob = float(rng.uniform(0.1, 0.9))
        self.gap_prob = float(rng.uniform(0.05, 0.25))
        el = np.deg2rad(rng.uniform(25.0, 60.0))
        az = rng.uniform(0.0, 2 * np.pi)
        self.sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        self.sky_horizon = np.array([0.80, 0.86, 0.92]) + rng.uniform(-0.05, 0.05, 3)
        self.sky_zenith = np.array([0.35, 0.55, 0.85]) + rng.uniform(-0.08, 0.08, 3)
        self.fog_dist = float(rng.uniform(350.0, 900.0))
        self.exposure = float(rng.uniform(0.9, 1.1))
        self.asphalt = float(rng.uniform(0.26, 0.38))
        self.salt = int(rng.integers(0, 2**31))
        # Moving traffic: one speed per lane so cars in a lane never run into each other.
        self.v_same = self.speed * float(rng.uniform(0.7, 1.3))
        self.v_opp = [-float(rng.uniform(0.8, 1.6)) for _ in range(self.lanes_opp)]
        self.lead = None
        if rng.uniform() < 0.5:  # a car ahead in the ego lane, keeping its distance
            self.lead = (float(rng.uniform(9.0, 28.0)), int(rng.integers(0, len(_PALETTE_CAR))),
                         int(rng.integers(0, 2**31)))
        self.v_max = max([abs(self.v_same)] + [abs(v) for v in self.v_opp]) + self.speed
        self._blocks: dict[int, Boxes] = {}

    # -- generation -------------------------------------------------------------------------
    def _block(self, b: int) -> Boxes:
        if b in self._blocks:
            return self._blocks[b]
        rng = _seq(self.seed, self.drive_index, 1, b + 2**31)
        out = Boxes()
        x_start, x_end = b * BLOCK_LEN, (b + 1) * BLOCK_LEN
        g = GROUND_Z
        for side in (-1, 1):
            curb = self.curb_r if side < 0 else self.curb_l
            walk = self.sidewalk_r if side < 0 else self.sidewalk_l
            self._buildings(rng, out, side, curb, walk, x_start, x_end)
            # parked cars on the parking strip
            y_mid = (self.y_right_edge - self.park_w / 2) if side < 0 else (
                self.y_left_edge + self.park_w / 2)
            x = x_start + rng.uniform(0.0, 4.0)
            while True:
                length = rng.uniform(3.6, 4.9)
                if x + length > x_end:
                    break
                if rng.uniform() < self.park_density:
                    self._car(rng, out, x, length, y_mid + rng.uniform(-0.15, 0.15), 0.0)
                    x += length + rng.uniform(0.6, 5.0)
                else:
                    x += rng.uniform(3.0, 8.0)
            # poles and trees on the sidewalk, near the curb
            x = x_start + rng.uniform(0.0, 12.0)
            while x < x_end - 0.5:
                yp = curb + side * rng.uniform(0.5, 0.9)
                if rng.uniform() < self.tree_prob:
                    th = rng.uniform(1.8, 2.8)
                    out.add((x - 0.15, yp - 0.15, g), (x + 0.15, yp + 0.15, g + th), TRUNK,
                            (0.36, 0.26, 0.17), rng.integers(0, 2**31))
                    cs = rng.uniform(1.8, 3.4)
                    ch = rng.uniform(1.8, 3.0)
                    cy = yp + side * rng.uniform(0.0, 0.6)
                    out.add((x - cs / 2, cy - cs / 2, g + th), (x + cs / 2, cy + cs / 2, g + th + ch),
                            CROWN, (0.20 + rng.uniform(-0.05, 0.08), 0.38 + rng.uniform(-0.08, 0.08),
                                    0.14), rng.integers(0, 2**31))
                else:
                    ph = rng.uniform(4.5, 7.5)
                    out.add((x - 0.08, yp - 0.08, g), (x + 0.08, yp + 0.08, g + ph), POLE,
                            (0.42, 0.43, 0.45), rng.integers(0, 2**31))
                    if rng.uniform() < 0.6:  # street-light arm reaching over the road
                        arm = rng.uniform(1.0, 2.2)
                        y0, y1 = sorted((yp, yp - side * arm))
                        out.add((x - 0.1, y0, g + ph - 0.25), (x + 0.1, y1, g + ph), POLE,
                                (0.38, 0.39, 0.41), rng.integers(0, 2**31))
                x += rng.uniform(8.0, 22.0)
        # moving traffic (positions at frame 0; they move with their lane speed)
        if self.lanes_same == 2 and rng.uniform() < 0.4:
            self._car(rng, out, rng.uniform(x_start, x_end - 5.0), rng.uniform(3.8, 4.9), LANE_W,
                      self.v_same)
        for k, v in enumerate(self.v_opp):
            if rng.uniform() < 0.5:
                y = self.y_centre + (k + 0.5) * LANE_W
                self._car(rng, out, rng.uniform(x_start, x_end - 5.0), rng.uniform(3.8, 4.9), y, v)
        self._blocks[b] = out
        return out

    def _buildings(self, rng, out: Boxes, side: int, curb: float, walk: float, x_start: float,
                   x_end: float) -> None:
        g = GROUND_Z
        x = x_start
        while x < x_end - 1.0:
            length = rng.uniform(7.0, 22.0)
            if x_end - (x + length) < 5.0:
                length = x_end - x
            x0, x1 = x + rng.uniform(0.0, 0.4), x + length - rng.uniform(0.0, 0.4)
            setback = rng.uniform(0.0, self.setback_max)
            if rng.uniform() < self.gap_prob:
                setback += rng.uniform(10.0, 25.0)  # open lot: a building further back
            face = curb + side * (walk + setback)
            depth = rng.uniform(8.0, 16.0)
            height = rng.uniform(*self.height_range)
            y0, y1 = sorted((face, face + side * depth))
            col = _PALETTE_WALL[rng.integers(0, len(_PALETTE_WALL))] * rng.uniform(0.85, 1.1)
            par = (rng.uniform(2.8, 3.6),  # floor height
                   rng.uniform(1.8, 3.2),  # window pitch
                   rng.uniform(0.35, 0.65),  # window width / pitch
                   rng.uniform(0.0, 3.0))  # window offset along the facade
            out.add((x0, y0, g), (x1, y1, g + height), FACADE, np.clip(col, 0, 1),
                    rng.integers(0, 2**31), par)
            if rng.uniform() < 0.3:  # roof structure set back from the facade
                inset = rng.uniform(1.0, 3.0)
                rh = rng.uniform(1.5, 3.5)
                ry0, ry1 = (y0 + inset, y1 - 1.0) if side > 0 else (y0 + 1.0, y1 - inset)
                if ry1 - ry0 > 1.0 and x1 - x0 > 4.0:
                    out.add((x0 + 1.0, ry0, g + height), (x1 - 1.0, ry1, g + height + rh),
                            ROOF_BOX, np.clip(col * 0.8, 0, 1), rng.integers(0, 2**31))
            x += length

    @staticmethod
    def _car(rng, out: Boxes, x0: float, length: float, y_mid: float, vx: float,
             colour_index: int | None = None, salt: int | None = None) -> None:
        g = GROUND_Z
        width = rng.uniform(1.62, 1.9)
        body_h = rng.uniform(0.65, 0.9)
        cabin_h = rng.uniform(0.42, 0.62)
        ci = int(rng.integers(0, len(_PALETTE_CAR))) if colour_index is None else colour_index
        col = _PALETTE_CAR[ci]
        s = int(rng.integers(0, 2**31)) if salt is None else salt
        z0 = g + 0.14
        out.add((x0, y_mid - width / 2, z0), (x0 + length, y_mid + width / 2, z0 + body_h), CAR_BODY,
                col, s, (length, width, 0.0, 0.0), vx)
        c0 = x0 + length * rng.uniform(0.22, 0.32)
        c1 = x0 + length * rng.uniform(0.72, 0.82)
        out.add((c0, y_mid - width / 2 + 0.08, z0 + body_h), (c1, y_mid + width / 2 - 0.08,
                                                           z0 + body_h + cabin_h), CAR_CABIN, col,
                s + 1, (0.0, 0.0, 0.0, 0.0), vx)

    # -- per frame --------------------------------------------------------------------------
    def x_ego(self, frame: int) -> float:
        return self.speed * frame

    def frame_scene(self, frame: int) -> FrameScene:
        x_ego = self.x_ego(frame)
        reach = self.v_max * frame + 6.0  # how far a moving car can have travelled
        b0 = int(np.floor((x_ego - BEHIND - reach) / BLOCK_LEN))
        b1 = int(np.floor((x_ego + AHEAD + reach) / BLOCK_LEN))
        lo, hi, mat, col, salt, par, vx = [], [], [], [], [], [], []
        for b in range(b0, b1 + 1):
            blk = self._block(b)
            lo += blk.lo
            hi += blk.hi
            mat += blk.mat
            col += blk.colour
            salt += blk.salt
            par += blk.par
            vx += blk.vx
        g = GROUND_Z
        # sidewalks: long kerb-high slabs on both sides, clipped to the view window
        xa, xb = x_ego - BEHIND - 10.0, x_ego + AHEAD + 10.0
        for side, curb in ((-1, self.curb_r), (1, self.curb_l)):
            y0, y1 = sorted((curb, curb + side * 60.0))
            lo.append([xa, y0, g])
            hi.append([xb, y1, g + 0.15])
            mat.append(SIDEWALK)
            col.append([0.56, 0.55, 0.53])
            salt.append((self.salt + 17 * (side + 2)) & 0xFFFFFFFF)
            par.append([0.0, 0.0, 0.0, 0.0])
            vx.append(0.0)
        if self.lead is not None:
            dist, ci, s = self.lead
            extra = Boxes()
            self._car(_seq(self.seed, self.drive_index, 3), extra, dist, 4.4, 0.0, self.speed, ci, s)
            lo += extra.lo
            hi += extra.hi
            mat += extra.mat
            col += extra.colour
            salt += extra.salt
            par += extra.par
            vx += extra.vx
        lo_w = np.asarray(lo, dtype=np.float64).reshape(-1, 3)
        hi_w = np.asarray(hi, dtype=np.float64).reshape(-1, 3)
        shift = np.asarray(vx, dtype=np.float64) * frame
        lo_w[:, 0] += shift
        hi_w[:, 0] += shift
        keep = (hi_w[:, 0] > x_ego - BEHIND) & (lo_w[:, 0] < x_ego + AHEAD)
        offset = np.array([x_ego, 0.0, 0.0])
        return FrameScene(
            x_ego=x_ego,
            lo=lo_w[keep] - offset,
            hi=hi_w[keep] - offset,
            lo_world=lo_w[keep],
            mat=np.asarray(mat, dtype=np.int16)[keep],
            colour=np.asarray(col, dtype=np.float32).reshape(-1, 3)[keep],
            salt=np.asarray(salt, dtype=np.uint32)[keep],
            par=np.asarray(par, dtype=np.float64).reshape(-1, 4)[keep],
            drive=self,
        )
