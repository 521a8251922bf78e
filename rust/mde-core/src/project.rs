//! Velodyne → sparse depth map, with the semantics behind the published Eigen-split GT
//! (SPEC §2.3): M = P_rect_0c · R_rect_00 · [R|T]; drop x_velo < 0; round-half-even then −1;
//! keep in-bounds pixels of the S_rect_02 size; the closest point wins; negatives become 0.

use crate::kitti::StereoCalib;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthMode {
    /// Camera-frame z (w after projection): training GT.
    CameraZ,
    /// Lidar forward distance x_velo: the raw Eigen test GT (monodepth2's evaluation export).
    VeloX,
}

impl DepthMode {
    pub fn parse(s: &str) -> Option<DepthMode> {
        match s {
            "camera_z" | "camera-z" | "z" => Some(DepthMode::CameraZ),
            "velo_x" | "velo-x" | "x" => Some(DepthMode::VeloX),
            _ => None,
        }
    }
}

/// Project a scan to an H×W depth map (0 = no point), row-major f32.
pub fn project(points: &[[f32; 4]], calib: &StereoCalib, mode: DepthMode) -> Vec<f32> {
    project_with_matrix(points, &calib.velo_to_image(), calib.width, calib.height, mode)
}

/// As [`project`], with the composed 3×4 velodyne→image matrix given directly.
pub fn project_with_matrix(
    points: &[[f32; 4]],
    m: &[f64; 12],
    width: u32,
    height: u32,
    mode: DepthMode,
) -> Vec<f32> {
    let (w, h) = (width as usize, height as usize);
    // Zero-initialised (calloc: no fill pass); 0 doubles as "no point yet" — a point at exactly
    // 0 m would end as 0 either way.
    let mut depth = vec![0.0f32; w * h];
    let mut negative = Vec::new();
    for p in points {
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        if x < 0.0 {
            continue;
        }
        let uw = m[0] * x + m[1] * y + m[2] * z + m[3];
        let vw = m[4] * x + m[5] * y + m[6] * z + m[7];
        let ww = m[8] * x + m[9] * y + m[10] * z + m[11];
        let u = (uw / ww).round_ties_even() - 1.0;
        let v = (vw / ww).round_ties_even() - 1.0;
        // NaN (ww = 0) fails every comparison and is dropped with the out-of-bounds points.
        if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
            continue;
        }
        let i = v as usize * w + u as usize;
        let d = match mode {
            DepthMode::CameraZ => ww,
            DepthMode::VeloX => x,
        } as f32;
        let cur = depth[i];
        if cur == 0.0 || d < cur {
            depth[i] = d;
            if d < 0.0 {
                negative.push(i);
            }
        }
    }
    // The reference keeps the per-pixel minimum and then zeroes negatives.
    for i in negative {
        depth[i] = 0.0;
    }
    depth
}

/// Metres → KITTI uint16 (× 256, rounded half-to-even like numpy, saturating; 0 stays "no measurement").
pub fn to_u16(depth_m: &[f32]) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&d| {
            if d > 0.0 && d.is_finite() {
                (d * 256.0).round_ties_even().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn calib() -> StereoCalib {
        StereoCalib {
            p_rect: [128.0, 0.0, 50.0, 0.0, 0.0, 128.0, 25.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            r_rect: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            // lidar x fwd, y left, z up → camera x right, y down, z fwd
            r_velo: [0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0],
            t_velo: [0.0, 0.0, 0.0],
            width: 100,
            height: 50,
            baseline_to_cam0: 0.0,
        }
    }

    #[test]
    fn closest_point_wins_and_behind_is_dropped() {
        let c = calib();
        // Both points land on the principal point (u = round(50) - 1 = 49, v = 24).
        let pts = [[10.0, 0.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0], [-5.0, 0.0, 0.0, 0.0]];
        let d = project(&pts, &c, DepthMode::CameraZ);
        assert_eq!(d[24 * 100 + 49], 5.0);
        assert_eq!(d.iter().filter(|&&x| x > 0.0).count(), 1);
    }

    #[test]
    fn rounding_is_half_even_minus_one() {
        let c = calib();
        // u = 128 * (-y)/x + 50 = 50.5 → rounds to 50 (even) → 49; 51.5 → 52 → 51.
        let d = project(
            &[[16.0, -0.0625, 0.0, 0.0], [16.0, -0.1875, 0.0, 0.0]],
            &c,
            DepthMode::VeloX,
        );
        assert_eq!(d[24 * 100 + 49], 16.0);
        assert_eq!(d[24 * 100 + 51], 16.0);
        assert_eq!(d.iter().filter(|&&x| x > 0.0).count(), 2);
    }

    #[test]
    fn u16_quantisation() {
        assert_eq!(
            to_u16(&[0.0, 1.0, 300.0, -1.0, f32::NAN]),
            vec![0, 256, 65535, 0, 0]
        );
    }
}
