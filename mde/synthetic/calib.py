"""KITTI 2011_09_26 calibration: the published constants, their text files, and derived geometry.

The numbers are the ones shipped in KITTI raw's ``2011_09_26_calib.zip`` (SPEC §2.2 lists the keys).
The synthetic world renders with exactly these matrices, so a loader that reads the text files and
projects with SPEC §2.3 semantics sees the same geometry the renderer used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DATE = "2011_09_26"

# --- calib_cam_to_cam.txt -----------------------------------------------------------------------
CAM_CALIB_TIME = "09-Jan-2012 13:57:47"
CORNER_DIST = 9.950000e-02

S_UNRECT = (1.392000e03, 5.120000e02)
S_RECT = (1.242000e03, 3.750000e02)
WIDTH = int(S_RECT[0])  # 1242
HEIGHT = int(S_RECT[1])  # 375

K = {
    0: (9.842439e02, 0.0, 6.900000e02, 0.0, 9.808141e02, 2.331966e02, 0.0, 0.0, 1.0),
    1: (9.895267e02, 0.0, 7.020000e02, 0.0, 9.878386e02, 2.455590e02, 0.0, 0.0, 1.0),
    2: (9.597910e02, 0.0, 6.960217e02, 0.0, 9.569251e02, 2.241806e02, 0.0, 0.0, 1.0),
    3: (9.037596e02, 0.0, 6.957519e02, 0.0, 9.019653e02, 2.242509e02, 0.0, 0.0, 1.0),
}
D = {
    0: (-3.728755e-01, 2.037299e-01, 2.219027e-03, 1.383707e-03, -7.233722e-02),
    1: (-3.644661e-01, 1.790019e-01, 1.148107e-03, -6.298563e-04, -5.314062e-02),
    2: (-3.691481e-01, 1.968681e-01, 1.353473e-03, 5.677587e-04, -6.770705e-02),
    3: (-3.639558e-01, 1.788651e-01, 6.029694e-04, -3.922424e-04, -5.382460e-02),
}
R = {
    0: (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
    1: (9.993513e-01, 1.860866e-02, -3.083487e-02, -1.887662e-02, 9.997863e-01, -8.421873e-03,
        3.067156e-02, 8.998467e-03, 9.994890e-01),
    2: (9.999758e-01, -5.267463e-03, -4.552439e-03, 5.251945e-03, 9.999804e-01, -3.413835e-03,
        4.570332e-03, 3.389843e-03, 9.999838e-01),
    3: (9.995599e-01, 1.699522e-02, -2.431313e-02, -1.704422e-02, 9.998531e-01, -1.809756e-03,
        2.427880e-02, 2.223358e-03, 9.997028e-01),
}
T = {
    0: (2.573699e-16, -1.059758e-16, 1.614870e-16),
    1: (-5.370000e-01, 4.822061e-03, -1.252488e-02),
    2: (5.956621e-02, 2.900141e-04, 2.577209e-03),
    3: (-4.731050e-01, 5.551470e-03, -5.250882e-03),
}
R_RECT = {
    0: (9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
        7.402527e-03, 4.351614e-03, 9.999631e-01),
    1: (9.996878e-01, -8.976826e-03, 2.331651e-02, 8.876121e-03, 9.999508e-01, 4.418952e-03,
        -2.335503e-02, -4.210612e-03, 9.997184e-01),
    2: (9.998817e-01, 1.511453e-02, -2.841595e-03, -1.511724e-02, 9.998853e-01, -9.338510e-04,
        2.827154e-03, 9.766976e-04, 9.999955e-01),
    3: (9.998321e-01, -7.193136e-03, 1.685599e-02, 7.232804e-03, 9.999712e-01, -2.293585e-03,
        -1.683901e-02, 2.415116e-03, 9.998553e-01),
}
P_RECT = {
    0: (7.215377e02, 0.0, 6.095593e02, 0.0, 0.0, 7.215377e02, 1.728540e02, 0.0, 0.0, 0.0, 1.0, 0.0),
    1: (7.215377e02, 0.0, 6.095593e02, -3.875744e02, 0.0, 7.215377e02, 1.728540e02, 0.0,
        0.0, 0.0, 1.0, 0.0),
    2: (7.215377e02, 0.0, 6.095593e02, 4.485728e01, 0.0, 7.215377e02, 1.728540e02, 2.163791e-01,
        0.0, 0.0, 1.0, 2.745884e-03),
    3: (7.215377e02, 0.0, 6.095593e02, -3.395242e02, 0.0, 7.215377e02, 1.728540e02, 2.199936e00,
        0.0, 0.0, 1.0, 2.729905e-03),
}

# --- calib_velo_to_cam.txt ----------------------------------------------------------------------
VELO_CALIB_TIME = "15-Mar-2012 11:37:16"
VELO_R = (7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04, -9.998902e-01,
          9.998621e-01, 7.523790e-03, 1.480755e-02)
VELO_T = (-4.069766e-03, -7.631618e-02, -2.717806e-01)
DELTA_F = (0.0, 0.0)
DELTA_C = (0.0, 0.0)

# --- calib_imu_to_velo.txt ----------------------------------------------------------------------
IMU_CALIB_TIME = "25-May-2012 16:47:16"
IMU_R = (9.999976e-01, 7.553071e-04, -2.035826e-03, -7.854027e-04, 9.998898e-01, -1.482298e-02,
         2.024406e-03, 1.482454e-02, 9.998881e-01)
IMU_T = (-8.086759e-01, 3.195559e-01, -7.997231e-01)


def _fmt(values: tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(v):e}" for v in values)


def cam_to_cam_text() -> str:
    """Contents of ``calib_cam_to_cam.txt``, line for line in KITTI's order and ``%e`` format."""
    lines = [f"calib_time: {CAM_CALIB_TIME}", f"corner_dist: {CORNER_DIST:e}"]
    for c in range(4):
        lines += [
            f"S_{c:02d}: {_fmt(S_UNRECT)}",
            f"K_{c:02d}: {_fmt(K[c])}",
            f"D_{c:02d}: {_fmt(D[c])}",
            f"R_{c:02d}: {_fmt(R[c])}",
            f"T_{c:02d}: {_fmt(T[c])}",
            f"S_rect_{c:02d}: {_fmt(S_RECT)}",
            f"R_rect_{c:02d}: {_fmt(R_RECT[c])}",
            f"P_rect_{c:02d}: {_fmt(P_RECT[c])}",
        ]
    return "\n".join(lines) + "\n"


def velo_to_cam_text() -> str:
    """Contents of ``calib_velo_to_cam.txt``."""
    return (
        f"calib_time: {VELO_CALIB_TIME}\nR: {_fmt(VELO_R)}\nT: {_fmt(VELO_T)}\n"
        f"delta_f: {_fmt(DELTA_F)}\ndelta_c: {_fmt(DELTA_C)}\n"
    )


def imu_to_velo_text() -> str:
    """Contents of ``calib_imu_to_velo.txt``."""
    return f"calib_time: {IMU_CALIB_TIME}\nR: {_fmt(IMU_R)}\nT: {_fmt(IMU_T)}\n"


def _parsed(values: tuple[float, ...]) -> np.ndarray:
    # Round-trip through the %e text so the renderer uses the numbers a loader will read.
    return np.array([float(f"{float(v):e}") for v in values], dtype=np.float64)


@dataclass(frozen=True)
class CameraGeometry:
    """Rectified camera ``cam`` (2 or 3) relative to the velodyne frame.

    ``A``/``b`` map a velodyne point p to camera-c coordinates X = A·p + b, where X is the rectified
    cam-0 point R_rect_00·(R·p + T) shifted by t = K⁻¹·P_rect_0c[:, 3]. Then P_rect_0c·R_rect·[R|T]·p
    = K·X, so X's z is exactly the ``w`` (camera_z) of SPEC §2.3.
    """

    cam: int
    K: np.ndarray  # 3×3, P_rect_0c[:, :3]
    A: np.ndarray  # 3×3
    b: np.ndarray  # 3
    A_inv: np.ndarray  # 3×3
    centre: np.ndarray  # camera centre in velodyne coordinates
    M: np.ndarray  # 3×4, P_rect_0c · R_rect · [R|T]


def camera_geometry(cam: int) -> CameraGeometry:
    P = _parsed(P_RECT[cam]).reshape(3, 4)
    Kc = P[:, :3]
    t = np.linalg.solve(Kc, P[:, 3])
    Rr = _parsed(R_RECT[0]).reshape(3, 3)
    Rv = _parsed(VELO_R).reshape(3, 3)
    Tv = _parsed(VELO_T)
    A = Rr @ Rv
    b = Rr @ Tv + t
    A_inv = np.linalg.inv(A)
    Rt = np.hstack([Rv, Tv[:, None]])
    R4 = np.eye(4)
    R4[:3, :3] = Rr
    M = P @ R4 @ np.vstack([Rt, [0.0, 0.0, 0.0, 1.0]])
    return CameraGeometry(cam=cam, K=Kc, A=A, b=b, A_inv=A_inv, centre=-(A_inv @ b), M=M)
