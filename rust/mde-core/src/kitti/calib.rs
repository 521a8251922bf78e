use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{CoreError, Result};

/// A parsed `key: values` calibration file. Values that all parse as floats are numeric;
/// anything else (`calib_time`) stays a string.
#[derive(Debug, Clone, Default)]
pub struct CalibFile {
    pub path: PathBuf,
    pub numeric: BTreeMap<String, Vec<f64>>,
    pub text: BTreeMap<String, String>,
}

impl CalibFile {
    pub fn read(path: &Path) -> Result<Self> {
        let s = std::fs::read_to_string(path).map_err(|e| CoreError::io(path, e))?;
        Self::parse(path, &s)
    }

    pub fn parse(path: &Path, s: &str) -> Result<Self> {
        let mut out = CalibFile {
            path: path.to_path_buf(),
            ..Default::default()
        };
        for (lineno, line) in s.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                return Err(CoreError::format(
                    path,
                    format!("line {}: expected `key: values`, got {line:?}", lineno + 1),
                ));
            };
            let key = key.trim().to_string();
            let value = value.trim();
            let parsed: std::result::Result<Vec<f64>, _> =
                value.split_whitespace().map(str::parse::<f64>).collect();
            match parsed {
                Ok(v) if !v.is_empty() => {
                    out.numeric.insert(key, v);
                }
                _ => {
                    out.text.insert(key, value.to_string());
                }
            }
        }
        Ok(out)
    }

    /// A numeric key with exactly `n` values, or an error naming the key, the file and
    /// what was found (a malformed number leaves the key as text, which is reported here).
    pub fn get(&self, key: &str, n: usize) -> Result<&[f64]> {
        match self.numeric.get(key) {
            Some(v) if v.len() == n => {
                if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
                    return Err(CoreError::format(
                        &self.path,
                        format!("key {key}: non-finite value {bad}"),
                    ));
                }
                Ok(v)
            }
            Some(v) => Err(CoreError::format(
                &self.path,
                format!("key {key}: expected {n} numbers, found {}", v.len()),
            )),
            None => match self.text.get(key) {
                Some(t) => Err(CoreError::format(
                    &self.path,
                    format!("key {key}: malformed number in {t:?} (expected {n} numbers)"),
                )),
                None => Err(CoreError::format(
                    &self.path,
                    format!("missing calibration key {key}"),
                )),
            },
        }
    }
}

/// What projection and intrinsics need from one date's calibration, for one camera (2 or 3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoCalib {
    /// P_rect_0c, row-major 3×4.
    pub p_rect: [f64; 12],
    /// R_rect_00, row-major 3×3. KITTI rectifies every camera with R_rect_00.
    pub r_rect: [f64; 9],
    /// Velodyne → camera 0 rotation (row-major) and translation.
    pub r_velo: [f64; 9],
    pub t_velo: [f64; 3],
    /// Image size from S_rect_02 (W, H); used for camera 3 too, as published GT does.
    pub width: u32,
    pub height: u32,
    /// Baseline to camera 0 implied by P_rect: -P[0][3] / P[0][0] (metres).
    pub baseline_to_cam0: f64,
}

impl StereoCalib {
    pub fn load(date_dir: &Path, cam: u8) -> Result<Self> {
        let c2c = CalibFile::read(&date_dir.join("calib_cam_to_cam.txt"))?;
        let v2c = CalibFile::read(&date_dir.join("calib_velo_to_cam.txt"))?;
        Self::from_files(&c2c, &v2c, cam)
    }

    pub fn from_files(c2c: &CalibFile, v2c: &CalibFile, cam: u8) -> Result<Self> {
        if cam != 2 && cam != 3 {
            return Err(CoreError::Invalid(format!("camera must be 2 or 3, got {cam}")));
        }
        let p = c2c.get(&format!("P_rect_0{cam}"), 12)?;
        let r = c2c.get("R_rect_00", 9)?;
        let s = c2c.get("S_rect_02", 2)?;
        let rv = v2c.get("R", 9)?;
        let tv = v2c.get("T", 3)?;
        let (w, h) = (s[0], s[1]);
        if !(w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0 && w <= 65535.0 && h <= 65535.0) {
            return Err(CoreError::format(
                &c2c.path,
                format!("S_rect_02: bad image size {w} x {h}"),
            ));
        }
        if p[0] == 0.0 {
            return Err(CoreError::format(
                &c2c.path,
                format!("P_rect_0{cam}: zero focal length"),
            ));
        }
        let mut out = StereoCalib {
            p_rect: [0.0; 12],
            r_rect: [0.0; 9],
            r_velo: [0.0; 9],
            t_velo: [0.0; 3],
            width: w as u32,
            height: h as u32,
            baseline_to_cam0: -p[3] / p[0],
        };
        out.p_rect.copy_from_slice(p);
        out.r_rect.copy_from_slice(r);
        out.r_velo.copy_from_slice(rv);
        out.t_velo.copy_from_slice(tv);
        Ok(out)
    }

    /// M = P_rect · R_rect · [R|T] as a row-major 3×4 (f64, so the rounding step sees the same
    /// values a float64 numpy implementation does).
    pub fn velo_to_image(&self) -> [f64; 12] {
        // [R|T] as 4x4, R_rect as 4x4.
        let mut rt = [[0.0f64; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                rt[i][j] = self.r_velo[3 * i + j];
            }
            rt[i][3] = self.t_velo[i];
        }
        rt[3][3] = 1.0;
        let mut rr = [[0.0f64; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                rr[i][j] = self.r_rect[3 * i + j];
            }
        }
        rr[3][3] = 1.0;
        // (P · R_rect) · [R|T], the association order of the usual float64 reference.
        let mut pr = [[0.0f64; 4]; 3];
        for (i, row) in pr.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..4).map(|k| self.p_rect[4 * i + k] * rr[k][j]).sum();
            }
        }
        let mut m = [0.0f64; 12];
        for i in 0..3 {
            for j in 0..4 {
                m[4 * i + j] = (0..4).map(|k| pr[i][k] * rt[k][j]).sum();
            }
        }
        m
    }

    /// (fx, fy, cx, cy) of the rectified camera at native resolution.
    pub fn intrinsics(&self) -> [f64; 4] {
        [self.p_rect[0], self.p_rect[5], self.p_rect[2], self.p_rect[6]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const C2C: &str = "calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 1.242000e+03 3.750000e+02\n\
R_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: 721.5 0 609.5 44.8 0 721.5 172.8 0.2 0 0 1 0.002\n\
P_rect_03: 721.5 0 609.5 -339.5 0 721.5 172.8 2.2 0 0 1 0.002\n";
    const V2C: &str = "calib_time: x\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 -0.08 -0.27\n";

    #[test]
    fn parses_numeric_and_text() {
        let c = CalibFile::parse(Path::new("c.txt"), C2C).unwrap();
        assert_eq!(c.text["calib_time"], "09-Jan-2012 13:57:47");
        assert_eq!(c.get("S_rect_02", 2).unwrap(), &[1242.0, 375.0]);
    }

    #[test]
    fn missing_and_malformed_keys_are_named() {
        let c = CalibFile::parse(Path::new("c.txt"), "P_rect_02: 1 2 x 4\n").unwrap();
        let e = c.get("P_rect_02", 12).unwrap_err().to_string();
        assert!(e.contains("c.txt") && e.contains("malformed number"), "{e}");
        let e = c.get("R_rect_00", 9).unwrap_err().to_string();
        assert!(e.contains("missing calibration key R_rect_00"), "{e}");
        let bad = CalibFile::parse(Path::new("c.txt"), "no colon here\n")
            .unwrap_err()
            .to_string();
        assert!(bad.contains("line 1"), "{bad}");
    }

    #[test]
    fn stereo_calib_composes_matrix() {
        let c = CalibFile::parse(Path::new("c"), C2C).unwrap();
        let v = CalibFile::parse(Path::new("v"), V2C).unwrap();
        let s = StereoCalib::from_files(&c, &v, 2).unwrap();
        assert_eq!((s.width, s.height), (1242, 375));
        let m = s.velo_to_image();
        // Point 10 m ahead on the lidar axis maps to camera z ≈ 10 - 0.27 + 0.002.
        let w = m[8] * 10.0 + m[11];
        assert!((w - (10.0 - 0.27 + 0.002)).abs() < 1e-9);
        assert!(StereoCalib::from_files(&c, &v, 1).is_err());
    }
}
