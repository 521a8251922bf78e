use std::path::Path;

use crate::error::{CoreError, Result};

/// The largest scan read: 1 GiB (64 M points; a KITTI scan is ~2 MB), checked on the file's
/// size before the point buffer is allocated.
pub const MAX_SCAN_BYTES: usize = 1 << 30;

/// Read a velodyne `.bin` scan: little-endian f32 × 4 per point (x fwd, y left, z up, reflectance).
///
/// The file is read whole (a scan is ~2 MB) rather than memory-mapped: a mapping of a file that
/// another process truncates would fault, and the copy is cheap next to projection. A file that
/// shrinks between the size check and the read fails the read with an error naming it.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    use std::io::Read;
    let io = |e| CoreError::io(path, e);
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len() as usize;
    check_size(path, len)?;
    // Read straight into the point buffer: one allocation and one copy instead of two.
    let mut pts = vec![[0.0f32; 4]; len / 16];
    f.read_exact(bytemuck::cast_slice_mut(&mut pts)).map_err(io)?;
    if cfg!(target_endian = "big") {
        for p in &mut pts {
            *p = p.map(|v| f32::from_bits(u32::from_le(v.to_bits())));
        }
    }
    check_finite(path, &pts)?;
    Ok(pts)
}

fn check_size(path: &Path, len: usize) -> Result<()> {
    if len > MAX_SCAN_BYTES {
        return Err(CoreError::format(
            path,
            format!("velodyne scan of {len} bytes is over the {MAX_SCAN_BYTES}-byte limit"),
        ));
    }
    if !len.is_multiple_of(16) {
        return Err(CoreError::format(
            path,
            format!(
                "velodyne scan size {len} bytes is not a multiple of 16 (x, y, z, reflectance as float32): truncated or not a scan"
            ),
        ));
    }
    Ok(())
}

fn check_finite(path: &Path, pts: &[[f32; 4]]) -> Result<()> {
    // One branch-free pass over the exponent bits (vectorises); find the culprit only on failure.
    const EXP: u32 = 0x7f80_0000;
    let bad = pts.iter().fold(false, |acc, p| {
        acc | ((p[0].to_bits() & EXP) == EXP)
            | ((p[1].to_bits() & EXP) == EXP)
            | ((p[2].to_bits() & EXP) == EXP)
    });
    if !bad {
        return Ok(());
    }
    if let Some(i) = pts
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()))
    {
        let p = pts[i];
        return Err(CoreError::format(
            path,
            format!(
                "point {i} has a non-finite coordinate ({}, {}, {})",
                p[0], p[1], p[2]
            ),
        ));
    }
    Ok(())
}

pub fn parse_velodyne(path: &Path, bytes: &[u8]) -> Result<Vec<[f32; 4]>> {
    check_size(path, bytes.len())?;
    let pts: Vec<[f32; 4]> = bytes
        .as_chunks::<16>()
        .0
        .iter()
        .map(|c| {
            let w: [[u8; 4]; 4] = bytemuck::cast(*c);
            w.map(f32::from_le_bytes)
        })
        .collect();
    check_finite(path, &pts)?;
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
        // The file reader (no intermediate byte buffer) agrees and names the file on errors.
        let dir = crate::scratch::ScratchDir::new();
        let f = dir.path().join("0000000001.bin");
        let mut many = Vec::new();
        for i in 0..1001 {
            for v in [i as f32, -(i as f32), 0.25 * i as f32, 1.0] {
                many.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(&f, &many).unwrap();
        assert_eq!(read_velodyne(&f).unwrap(), parse_velodyne(&f, &many).unwrap());
        assert_eq!(read_velodyne(&f).unwrap()[1000], [1000.0, -1000.0, 250.0, 1.0]);
        many[16 * 700 + 8..16 * 700 + 12].copy_from_slice(&f32::INFINITY.to_le_bytes());
        std::fs::write(&f, &many).unwrap();
        let e = read_velodyne(&f).unwrap_err().to_string();
        assert!(e.contains("0000000001.bin") && e.contains("point 700"), "{e}");
        std::fs::write(&f, &many[..many.len() - 3]).unwrap();
        assert!(
            read_velodyne(&f)
                .unwrap_err()
                .to_string()
                .contains("multiple of 16")
        );
    }
}
