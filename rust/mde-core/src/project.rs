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
    // Zero-initialised (calloc: no fill pass); 0 doubles as "no point yet" — a point at exactly
    // 0 m would end as 0 either way.
    let mut map = DepthMap {
        depth: vec![0.0f32; width as usize * height as usize],
        negative: Vec::new(),
    };
    kernels::project_into(points, m, width, height, mode, &mut map);
    // The reference keeps the per-pixel minimum and then zeroes negatives.
    for &i in &map.negative {
        map.depth[i] = 0.0;
    }
    map.depth
}

struct DepthMap {
    depth: Vec<f32>,
    /// Pixels that took a negative depth (points behind the camera plane that still project
    /// in bounds); zeroed after every point has been seen.
    negative: Vec<usize>,
}

impl DepthMap {
    #[inline(always)]
    fn deposit(&mut self, i: usize, d: f32) {
        let cur = self.depth[i];
        if cur == 0.0 || d < cur {
            self.depth[i] = d;
            if d < 0.0 {
                self.negative.push(i);
            }
        }
    }
}

/// Round half to even for 0 ≤ x < 2^52 under the default rounding mode, in two adds (no libm
/// call: `round_ties_even` is one without SSE4.1). Negative x lands at ≤ 0, x ≥ 2^52 stays
/// ≥ 2^52 and NaN stays NaN, so the bounds test after `- 1` rejects exactly what it would
/// reject after a true rounding.
#[inline(always)]
fn round_half_even_nonneg(x: f64) -> f64 {
    (x + TWO52) - TWO52
}

const TWO52: f64 = 4_503_599_627_370_496.0;

/// The per-point projection kernels: a scalar one (also the reference), and on x86_64 an AVX
/// one (4 points per instruction, detected at run time). Both compute the same f64 expressions
/// in the same order, so they agree bit for bit (tested below).
mod kernels {
    use super::{DepthMap, DepthMode, TWO52, round_half_even_nonneg};

    pub(super) fn project_into(
        points: &[[f32; 4]],
        m: &[f64; 12],
        width: u32,
        height: u32,
        mode: DepthMode,
        out: &mut DepthMap,
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            // The AVX kernel converts pixel indices through i32.
            let small = (width as u64) * (height as u64) <= i32::MAX as u64;
            if small && std::arch::is_x86_feature_detected!("avx") {
                // SAFETY: AVX is present (checked just above).
                unsafe { x86::avx(points, m, width, height, mode, out) };
                return;
            }
        }
        scalar(points, m, width, height, mode, out);
    }

    pub(super) fn scalar(
        points: &[[f32; 4]],
        m: &[f64; 12],
        width: u32,
        height: u32,
        mode: DepthMode,
        out: &mut DepthMap,
    ) {
        let (w, h) = (width as f64, height as f64);
        for p in points {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            // NaN goes on and fails the bounds test.
            if x < 0.0 {
                continue;
            }
            let uw = m[0] * x + m[1] * y + m[2] * z + m[3];
            let vw = m[4] * x + m[5] * y + m[6] * z + m[7];
            let ww = m[8] * x + m[9] * y + m[10] * z + m[11];
            let u = round_half_even_nonneg(uw / ww) - 1.0;
            let v = round_half_even_nonneg(vw / ww) - 1.0;
            // NaN (ww = 0) fails every comparison and is dropped with the out-of-bounds points.
            if !(u >= 0.0 && v >= 0.0 && u < w && v < h) {
                continue;
            }
            let d = match mode {
                DepthMode::CameraZ => ww as f32,
                DepthMode::VeloX => p[0],
            };
            out.deposit((v * w + u) as usize, d);
        }
    }

    #[cfg(target_arch = "x86_64")]
    pub(super) mod x86 {
        use std::arch::x86_64::*;

        use super::{DepthMap, DepthMode, TWO52, scalar};

        /// # Safety
        /// The CPU must support AVX.
        #[target_feature(enable = "avx")]
        pub unsafe fn avx(
            points: &[[f32; 4]],
            m: &[f64; 12],
            width: u32,
            height: u32,
            mode: DepthMode,
            out: &mut DepthMap,
        ) {
            let (quads, rest) = points.as_chunks::<4>();
            let mm: [__m256d; 12] = std::array::from_fn(|i| _mm256_set1_pd(m[i]));
            let (c, one, zero) = (_mm256_set1_pd(TWO52), _mm256_set1_pd(1.0), _mm256_setzero_pd());
            let (wv, hv) = (_mm256_set1_pd(width as f64), _mm256_set1_pd(height as f64));
            let sign = _mm256_set1_pd(-0.0);
            let (cu, ru) = (
                _mm256_set1_pd((width as f64 + 1.0) / 2.0),
                _mm256_set1_pd((width as f64 + 3.0) / 2.0),
            );
            let (cv, rv) = (
                _mm256_set1_pd((height as f64 + 1.0) / 2.0),
                _mm256_set1_pd((height as f64 + 3.0) / 2.0),
            );
            let mut idx = [0i32; 4];
            let mut dep = [0.0f32; 4];
            for q in quads {
                // SAFETY: each point is 16 readable bytes; the loads are unaligned.
                let (p0, p1, p2, p3) = unsafe {
                    (
                        _mm_loadu_ps(q[0].as_ptr()),
                        _mm_loadu_ps(q[1].as_ptr()),
                        _mm_loadu_ps(q[2].as_ptr()),
                        _mm_loadu_ps(q[3].as_ptr()),
                    )
                };
                let t0 = _mm_unpacklo_ps(p0, p1); // x0 x1 y0 y1
                let t1 = _mm_unpacklo_ps(p2, p3); // x2 x3 y2 y3
                let x = _mm256_cvtps_pd(_mm_movelh_ps(t0, t1));
                let front = _mm256_cmp_pd::<_CMP_GE_OQ>(x, zero);
                if _mm256_movemask_pd(front) == 0 {
                    continue;
                }
                let y = _mm256_cvtps_pd(_mm_movehl_ps(t1, t0));
                let z = _mm256_cvtps_pd(_mm_movelh_ps(_mm_unpackhi_ps(p0, p1), _mm_unpackhi_ps(p2, p3)));
                let row = |a: __m256d, b: __m256d, cc: __m256d, d: __m256d| {
                    _mm256_add_pd(
                        _mm256_add_pd(
                            _mm256_add_pd(_mm256_mul_pd(a, x), _mm256_mul_pd(b, y)),
                            _mm256_mul_pd(cc, z),
                        ),
                        d,
                    )
                };
                let uw = row(mm[0], mm[1], mm[2], mm[3]);
                let vw = row(mm[4], mm[5], mm[6], mm[7]);
                let ww = row(mm[8], mm[9], mm[10], mm[11]);
                // Most front quads miss the camera's field of view; reject them before the
                // divisions with |uw − c·ww| ≤ r·|ww| (in bounds needs uw/ww ∈ [0.5, w + 0.5);
                // the extra pixel of margin dwarfs the rounding error of this test).
                let aw = _mm256_andnot_pd(sign, ww);
                let near_u = _mm256_cmp_pd::<_CMP_LE_OQ>(
                    _mm256_andnot_pd(sign, _mm256_sub_pd(uw, _mm256_mul_pd(cu, ww))),
                    _mm256_mul_pd(ru, aw),
                );
                let near_v = _mm256_cmp_pd::<_CMP_LE_OQ>(
                    _mm256_andnot_pd(sign, _mm256_sub_pd(vw, _mm256_mul_pd(cv, ww))),
                    _mm256_mul_pd(rv, aw),
                );
                if _mm256_movemask_pd(_mm256_and_pd(front, _mm256_and_pd(near_u, near_v))) == 0 {
                    continue;
                }
                let u = _mm256_sub_pd(_mm256_sub_pd(_mm256_add_pd(_mm256_div_pd(uw, ww), c), c), one);
                let v = _mm256_sub_pd(_mm256_sub_pd(_mm256_add_pd(_mm256_div_pd(vw, ww), c), c), one);
                let inb = _mm256_and_pd(
                    _mm256_and_pd(
                        _mm256_cmp_pd::<_CMP_GE_OQ>(u, zero),
                        _mm256_cmp_pd::<_CMP_GE_OQ>(v, zero),
                    ),
                    _mm256_and_pd(
                        _mm256_cmp_pd::<_CMP_LT_OQ>(u, wv),
                        _mm256_cmp_pd::<_CMP_LT_OQ>(v, hv),
                    ),
                );
                let bits = _mm256_movemask_pd(_mm256_and_pd(front, inb));
                if bits == 0 {
                    continue;
                }
                // v·w + u is an exact integer below 2^31 for in-bounds lanes (`project_into`
                // sends larger maps elsewhere), so the truncating conversion is exact; f64 → f32
                // rounds to nearest like `as f32`.
                // SAFETY: the arrays hold four 32-bit values each.
                unsafe {
                    let i = _mm256_cvttpd_epi32(_mm256_add_pd(_mm256_mul_pd(v, wv), u));
                    _mm_storeu_si128(idx.as_mut_ptr().cast(), i);
                    let d = _mm256_cvtpd_ps(if mode == DepthMode::CameraZ { ww } else { x });
                    _mm_storeu_ps(dep.as_mut_ptr(), d);
                }
                for k in 0..4 {
                    if bits & (1 << k) != 0 {
                        out.deposit(idx[k] as usize, dep[k]);
                    }
                }
            }
            scalar(rest, m, width, height, mode, out);
        }
    }
}

/// Metres → KITTI uint16 (× 256, rounded half-to-even like numpy, saturating; 0 stays "no
/// measurement"). Branch-free so it vectorises: this runs over every pixel of a full frame.
pub fn to_u16(depth_m: &[f32]) -> Vec<u16> {
    const C: f32 = 8_388_608.0; // 2^23: (s + C) - C rounds half-even for 0 ≤ s < 2^23
    depth_m
        .iter()
        .map(|&d| {
            let s = (d * 256.0).min(65535.0);
            let q = ((s + C) - C).max(1.0);
            if d > 0.0 && d.is_finite() { q as u16 } else { 0 }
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
            to_u16(&[
                0.0,
                1.0,
                300.0,
                -1.0,
                f32::NAN,
                f32::INFINITY,
                1e-6,
                255.998,
                256.0
            ]),
            vec![0, 256, 65535, 0, 0, 0, 1, 65535, 65535]
        );
        // Ties go to even, as numpy's np.round does.
        assert_eq!(
            to_u16(&[0.5 / 256.0, 2.5 / 256.0, 3.5 / 256.0, 10.0 + 0.5 / 256.0]),
            vec![1, 2, 4, 2560]
        );
        let sweep: Vec<f32> = (0..200_000).map(|i| i as f32 * 0.0013).collect();
        let want: Vec<u16> = sweep
            .iter()
            .map(|&d| {
                if d > 0.0 {
                    (d * 256.0).round_ties_even().clamp(1.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect();
        assert_eq!(to_u16(&sweep), want);
    }

    /// Uniform in [−1, 1), from the crate's seeded generator.
    fn sym(rng: &mut rand_pcg::Pcg64) -> f32 {
        (crate::rng::unit(rng) * 2.0 - 1.0) as f32
    }

    type Kernel = fn(&[[f32; 4]], &[f64; 12], u32, u32, DepthMode, &mut DepthMap);

    fn run(kernel: Kernel, pts: &[[f32; 4]], m: &[f64; 12], mode: DepthMode) -> (Vec<f32>, Vec<usize>) {
        let mut map = DepthMap {
            depth: vec![0.0; 100 * 50],
            negative: vec![],
        };
        kernel(pts, m, 100, 50, mode, &mut map);
        (map.depth, map.negative)
    }

    #[test]
    fn kernels_agree_bit_for_bit() {
        let c = calib();
        let mut m = c.velo_to_image();
        // A touch of rotation and translation so every matrix entry matters.
        m[1] += 3.0;
        m[3] += 11.0;
        m[9] += 0.01;
        m[11] += 0.2;
        let mut st = crate::rng::sample_rng(7, 0, 0);
        let mut pts = Vec::new();
        for i in 0..20_001 {
            let x = 40.0 * sym(&mut st);
            let mut p = [x, 30.0 * sym(&mut st), 10.0 * sym(&mut st), 0.0];
            if i % 97 == 0 {
                p[0] = 0.0; // on the camera plane: ww may hit 0 or go negative
            }
            if i % 101 == 0 {
                // exact ties: u = 128·(−y)/x + 50 lands on k + 0.5
                p = [16.0, -(0.0625 * (i % 7) as f32 + 0.0625), 0.0, 0.0];
            }
            pts.push(p);
        }
        for mode in [DepthMode::CameraZ, DepthMode::VeloX] {
            let want = run(kernels::scalar, &pts, &m, mode);
            assert!(want.0.iter().filter(|&&d| d != 0.0).count() > 500);
            // Each kernel on the full set and on odd-sized tails.
            #[cfg(target_arch = "x86_64")]
            for n in [pts.len(), 3, 5, 7] {
                let want = run(kernels::scalar, &pts[..n], &m, mode);
                if std::arch::is_x86_feature_detected!("avx") {
                    let avx = |p: &[[f32; 4]], m: &[f64; 12], w, h, mode, out: &mut DepthMap| unsafe {
                        kernels::x86::avx(p, m, w, h, mode, out)
                    };
                    assert_eq!(run(avx, &pts[..n], &m, mode), want);
                }
            }
            // Against the libm rounding of the original formulation.
            let mut reference = vec![0.0f32; 100 * 50];
            for p in &pts {
                let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
                if x < 0.0 {
                    continue;
                }
                let ww = m[8] * x + m[9] * y + m[10] * z + m[11];
                let u = ((m[0] * x + m[1] * y + m[2] * z + m[3]) / ww).round_ties_even() - 1.0;
                let v = ((m[4] * x + m[5] * y + m[6] * z + m[7]) / ww).round_ties_even() - 1.0;
                if u >= 0.0 && v >= 0.0 && u < 100.0 && v < 50.0 {
                    let i = v as usize * 100 + u as usize;
                    let d = if mode == DepthMode::CameraZ {
                        ww as f32
                    } else {
                        p[0]
                    };
                    if reference[i] == 0.0 || d < reference[i] {
                        reference[i] = d;
                    }
                }
            }
            reference.iter_mut().for_each(|d| *d = d.max(0.0));
            assert_eq!(project_with_matrix(&pts, &m, 100, 50, mode), reference);
        }
    }
}
