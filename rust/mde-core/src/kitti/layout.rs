use std::fmt;
use std::path::{Path, PathBuf};

use crate::error::{CoreError, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub fn camera(self) -> u8 {
        match self {
            Side::Left => 2,
            Side::Right => 3,
        }
    }
    pub fn letter(self) -> char {
        match self {
            Side::Left => 'l',
            Side::Right => 'r',
        }
    }
    pub fn parse(s: &str) -> Option<Side> {
        match s {
            "l" | "2" | "image_02" => Some(Side::Left),
            "r" | "3" | "image_03" => Some(Side::Right),
            _ => None,
        }
    }
}

/// One camera image of one frame: `<date>/<drive> <frame:010d> <l|r>`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FrameRef {
    /// `<date>/<date>_drive_<dddd>_sync`
    pub drive: String,
    pub frame: u32,
    pub side: Side,
}

impl fmt::Display for FrameRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {:010} {}", self.drive, self.frame, self.side.letter())
    }
}

impl FrameRef {
    pub fn key(&self) -> String {
        self.to_string()
    }

    /// Parse a split line: monodepth2 style `<date>/<drive> <frame> <l|r>` (padded or not), or
    /// BTS style `<date>/<drive>/image_0c/data/<frame>.png <gt|None> <fx>`.
    pub fn parse_line(line: &str) -> std::result::Result<FrameRef, String> {
        let parts: Vec<&str> = line.split_whitespace().collect();
        if parts.is_empty() {
            return Err("empty line".into());
        }
        // An image path: BTS lists name PNGs; Monodepth's stereo lists name the JPEGs it
        // converted KITTI to ("left right" pairs: the first path names the frame).
        if let Some(stem) = parts[0]
            .strip_suffix(".png")
            .or_else(|| parts[0].strip_suffix(".jpg"))
        {
            let p: Vec<&str> = stem.split('/').collect();
            if p.len() != 5 || p[3] != "data" {
                return Err(format!(
                    "expected <date>/<drive>/image_0c/data/<frame>.png (or .jpg), got {:?}",
                    parts[0]
                ));
            }
            let side = Side::parse(p[2]).ok_or_else(|| format!("unknown camera folder {:?}", p[2]))?;
            let frame = p[4]
                .parse::<u32>()
                .map_err(|_| format!("bad frame number {:?}", p[4]))?;
            return Ok(FrameRef {
                drive: format!("{}/{}", p[0], p[1]),
                frame,
                side,
            });
        }
        if parts.len() != 3 {
            return Err(format!("expected `<date>/<drive> <frame> <l|r>`, got {line:?}"));
        }
        let drive = parts[0].trim_end_matches('/');
        if drive.split('/').count() != 2 {
            return Err(format!("expected <date>/<drive>, got {drive:?}"));
        }
        let frame = parts[1]
            .parse::<u32>()
            .map_err(|_| format!("bad frame number {:?}", parts[1]))?;
        let side = Side::parse(parts[2]).ok_or_else(|| format!("side must be l or r, got {:?}", parts[2]))?;
        Ok(FrameRef {
            drive: drive.to_string(),
            frame,
            side,
        })
    }

    pub fn date(&self) -> &str {
        self.drive.split('/').next().unwrap_or("")
    }

    pub fn drive_name(&self) -> &str {
        self.drive.split('/').nth(1).unwrap_or("")
    }

    pub fn image_path(&self, raw: &Path) -> PathBuf {
        raw.join(&self.drive)
            .join(format!("image_0{}", self.side.camera()))
            .join("data")
            .join(format!("{:010}.png", self.frame))
    }

    pub fn velodyne_path(&self, raw: &Path) -> PathBuf {
        raw.join(&self.drive)
            .join("velodyne_points")
            .join("data")
            .join(format!("{:010}.bin", self.frame))
    }

    pub fn date_dir(&self, raw: &Path) -> PathBuf {
        raw.join(self.date())
    }

    /// The annotated depth PNG, looked up in `train/`, `val/` or directly under `root`
    /// (KITTI ships train and val without a date level; users merge them).
    pub fn annotated_path(&self, root: &Path) -> Option<PathBuf> {
        let tail = Path::new(self.drive_name())
            .join("proj_depth")
            .join("groundtruth")
            .join(format!("image_0{}", self.side.camera()))
            .join(format!("{:010}.png", self.frame));
        for sub in ["train", "val", ""] {
            let p = if sub.is_empty() {
                root.join(&tail)
            } else {
                root.join(sub).join(&tail)
            };
            if p.is_file() {
                return Some(p);
            }
        }
        None
    }
}

/// Read a split file into frame references; errors name the file and line.
pub fn read_split(path: &Path) -> Result<Vec<FrameRef>> {
    let s = std::fs::read_to_string(path).map_err(|e| CoreError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in s.lines().enumerate() {
        if line.trim().is_empty() || line.trim_start().starts_with('#') {
            continue;
        }
        out.push(
            FrameRef::parse_line(line)
                .map_err(|m| CoreError::format(path, format!("line {}: {m}", i + 1)))?,
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_both_formats() {
        let a = FrameRef::parse_line("2011_09_26/2011_09_26_drive_0002_sync 69 l").unwrap();
        assert_eq!(a.key(), "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l");
        let b = FrameRef::parse_line(
            "2011_09_26/2011_09_26_drive_0057_sync/image_03/data/0000000116.png x/y.png 721.5377",
        )
        .unwrap();
        assert_eq!(b.key(), "2011_09_26/2011_09_26_drive_0057_sync 0000000116 r");
        // Monodepth's stereo pair lines (JPEG paths, left then right)
        let m = FrameRef::parse_line(
            "2011_09_30/2011_09_30_drive_0028_sync/image_02/data/0000001562.jpg \
             2011_09_30/2011_09_30_drive_0028_sync/image_03/data/0000001562.jpg",
        )
        .unwrap();
        assert_eq!(m.key(), "2011_09_30/2011_09_30_drive_0028_sync 0000001562 l");
        assert!(FrameRef::parse_line("2011_09_26/d/image_02/data/x.jpg").is_err());
        assert!(FrameRef::parse_line("2011_09_26/d 12 x").is_err());
        assert!(FrameRef::parse_line("2011_09_26/d twelve l").is_err());
    }

    #[test]
    fn paths() {
        let f = FrameRef::parse_line("2011_09_26/2011_09_26_drive_0001_sync 5 r").unwrap();
        let p = f.image_path(Path::new("/raw"));
        assert_eq!(
            p,
            Path::new("/raw/2011_09_26/2011_09_26_drive_0001_sync/image_03/data/0000000005.png")
        );
        assert!(
            f.velodyne_path(Path::new("/raw"))
                .ends_with("velodyne_points/data/0000000005.bin")
        );
    }
}
