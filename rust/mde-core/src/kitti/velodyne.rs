use std::path::Path;

use crate::error::{CoreError, Result};

/// Read a velodyne `.bin` scan: little-endian f32 × 4 per point (x fwd, y left, z up, reflectance).
///
/// The file is read whole (a scan is ~2 MB) rather than memory-mapped: a mapping of a file that
/// another process truncates would fault, and the copy is cheap next to projection.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    let bytes = std::fs::read(path).map_err(|e| CoreError::io(path, e))?;
    parse_velodyne(path, &bytes)
}

pub fn parse_velodyne(path: &Path, bytes: &[u8]) -> Result<Vec<[f32; 4]>> {
    if !bytes.len().is_multiple_of(16) {
        return Err(CoreError::format(
            path,
            format!(
                "velodyne scan size {} bytes is not a multiple of 16 (x, y, z, reflectance as float32): truncated or not a scan",
                bytes.len()
            ),
        ));
    }
    let mut pts = Vec::with_capacity(bytes.len() / 16);
    for (i, c) in bytes.chunks_exact(16).enumerate() {
        let f = |k: usize| f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]]);
        let p = [f(0), f(1), f(2), f(3)];
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            return Err(CoreError::format(
                path,
                format!(
                    "point {i} has a non-finite coordinate ({}, {}, {})",
                    p[0], p[1], p[2]
                ),
            ));
        }
        pts.push(p);
    }
    Ok(pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_odd_sizes_and_nan() {
        let p = Path::new("x.bin");
        assert!(
            parse_velodyne(p, &[0u8; 17])
                .unwrap_err()
                .to_string()
                .contains("multiple of 16")
        );
        let mut b = Vec::new();
        for v in [1.0f32, f32::NAN, 0.0, 0.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        assert!(
            parse_velodyne(p, &b)
                .unwrap_err()
                .to_string()
                .contains("non-finite")
        );
        let mut ok = Vec::new();
        for v in [1.0f32, 2.0, 3.0, 0.5] {
            ok.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(parse_velodyne(p, &ok).unwrap(), vec![[1.0, 2.0, 3.0, 0.5]]);
    }
}
