//! Frames of a generic folder layout (`mde prepare-folder`): each frame names its own files and
//! geometry (native size, intrinsics, lidar -> camera transform), and goes through the same
//! decode, projection ([`crate::project::project_with_matrix`], camera z), resize and packing
//! ([`super::store_sample`]) as a KITTI frame, so a KITTI frame rewritten into the layout is
//! stored the same.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::{RowId, SampleShardWriter, StoreOptions, store_sample};
use crate::error::{CoreError, Result};
use crate::image::{read_gray16, read_image_rgb8};
use crate::kitti::read_velodyne;
use crate::project::{DepthMode, project_with_matrix, to_u16};
use crate::shard::{Compression, Sample};

/// Where a folder frame's depth comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum FolderDepth {
    /// None: stored as a null depth in a split with a depth column.
    None,
    /// A uint16 PNG, metres x 256, 0 = no depth (KITTI's convention), at the image's size.
    Png(PathBuf),
    /// A scan of float32 x, y, z, intensity points, projected with this 3x4 lidar -> image
    /// matrix ([`camera_matrix`]).
    Lidar { path: PathBuf, matrix: [f64; 12] },
}

/// One camera image of a folder dataset and everything needed to store it.
#[derive(Debug, Clone)]
pub struct FolderFrame {
    pub id: RowId,
    pub image: PathBuf,
    /// Native (height, width) the calibration declares; the image must have it.
    pub size: (u32, u32),
    /// Native fx, fy, cx, cy.
    pub intrinsics: [f64; 4],
    pub depth: FolderDepth,
    /// The calibration file, named when the image does not match it.
    pub calib: PathBuf,
}

/// `[K | 0] · T` as a row-major 3×4: K from `[fx, fy, cx, cy]` (no skew), `T` the row-major
/// 4×4 lidar → camera transform. Summed in the order of KITTI's `P_rect · (R_rect · [R|T])`
/// ([`crate::kitti::StereoCalib::velo_to_image`]), in f64.
pub fn camera_matrix(intrinsics: [f64; 4], t: &[f64; 16]) -> [f64; 12] {
    let [fx, fy, cx, cy] = intrinsics;
    let k = [[fx, 0.0, cx, 0.0], [0.0, fy, cy, 0.0], [0.0, 0.0, 1.0, 0.0]];
    let mut m = [0.0f64; 12];
    for i in 0..3 {
        for j in 0..4 {
            m[4 * i + j] = (0..4).map(|r| k[i][r] * t[4 * r + j]).sum();
        }
    }
    m
}

/// Decode, project or read the depth, resize and package one folder frame.
pub fn prepare_folder_frame(f: &FolderFrame, o: &StoreOptions) -> Result<Sample> {
    let img = read_image_rgb8(&f.image)?;
    let (h, w) = f.size;
    if (img.width, img.height) != (w, h) {
        return Err(CoreError::format(
            &f.image,
            format!(
                "image is {}x{} but {} says size [{h}, {w}] (H, W)",
                img.width,
                img.height,
                f.calib.display()
            ),
        ));
    }
    let depth = match &f.depth {
        FolderDepth::None => None,
        FolderDepth::Png(p) => {
            let g = read_gray16(p)?;
            if (g.width, g.height) != (w, h) {
                return Err(CoreError::format(
                    p,
                    format!("depth map is {}x{} but its image is {w}x{h}", g.width, g.height),
                ));
            }
            Some(g.data)
        }
        FolderDepth::Lidar { path, matrix } => {
            let pts = read_velodyne(path)?;
            Some(to_u16(&project_with_matrix(
                &pts,
                matrix,
                w,
                h,
                DepthMode::CameraZ,
            )))
        }
    };
    store_sample(f.id.clone(), &img, depth, f.intrinsics, o)
}

/// Writes one prepared shard of folder frames (see [`SampleShardWriter`]).
pub struct FolderWriter {
    shard: SampleShardWriter,
    store: StoreOptions,
}

impl FolderWriter {
    pub fn create(
        path: &Path,
        has_depth: bool,
        store: StoreOptions,
        compression: Compression,
        level: Option<i32>,
        metadata: HashMap<String, String>,
        workers: usize,
        batch_rows: usize,
    ) -> Result<Self> {
        let shard = SampleShardWriter::create(
            path,
            has_depth,
            store.size,
            compression,
            level,
            metadata,
            workers,
            batch_rows,
        )?;
        Ok(Self { shard, store })
    }

    /// Prepare and append these frames. Returns the keys stored with a null depth.
    pub fn add(&mut self, frames: &[FolderFrame]) -> Result<Vec<String>> {
        let store = self.store;
        self.shard.add_with(frames, |f| prepare_folder_frame(f, &store))
    }

    pub fn finish(&mut self) -> Result<usize> {
        self.shard.finish()
    }

    pub fn abort(&mut self) {
        self.shard.abort()
    }

    pub fn rows(&self) -> usize {
        self.shard.rows()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::{Gray16, Rgb8, encode_gray16, encode_rgb8};
    use crate::kitti::{CalibFile, StereoCalib};
    use crate::resize::{ImageFilter, SparseResize};

    const C2C: &str = "S_rect_02: 8 6\nR_rect_00: 0.9999 0.0098 -0.0074 -0.0099 0.9999 -0.0043 0.0074 0.0044 0.9999\n\
P_rect_02: 5 0 3.5 0.4 0 5 2.5 0.002 0 0 1 0.0027\n";
    const V2C: &str =
        "R: 0.0075 -0.9999 -0.0006 0.0148 0.0007 -0.9998 0.9998 0.0075 0.0148\nT: -0.004 -0.076 -0.27\n";

    fn id(key: &str) -> RowId {
        RowId {
            key: key.into(),
            drive: "seq".into(),
            frame: 3,
            side: "l".into(),
        }
    }

    /// A KITTI calibration rewritten as K and T = [I | K^-1 p] · R_rect · [R|T] projects a scan
    /// to the same depth map as the KITTI path.
    #[test]
    fn folder_projection_matches_kitti() {
        let c = CalibFile::parse(Path::new("c"), C2C).unwrap();
        let v = CalibFile::parse(Path::new("v"), V2C).unwrap();
        let s = StereoCalib::from_files(&c, &v, 2).unwrap();
        let p = s.p_rect;
        let (fx, fy, cx, cy) = (p[0], p[5], p[2], p[6]);
        let tz = p[11];
        let t_off = [(p[3] - cx * tz) / fx, (p[7] - cy * tz) / fy, tz];
        // R_rect · [R|T] as 4x4, then the offset added to the translation column.
        let mut t = [0.0f64; 16];
        for i in 0..3 {
            for j in 0..4 {
                let rt = |r: usize, col: usize| -> f64 {
                    if col < 3 {
                        s.r_velo[3 * r + col]
                    } else {
                        s.t_velo[r]
                    }
                };
                t[4 * i + j] = (0..3).map(|r| s.r_rect[3 * i + r] * rt(r, j)).sum();
            }
            t[4 * i + 3] += t_off[i];
        }
        t[15] = 1.0;
        let m = camera_matrix([fx, fy, cx, cy], &t);
        let pts: Vec<[f32; 4]> = (0..400)
            .map(|i| {
                let a = i as f32 * 0.37;
                [4.0 + (i % 17) as f32, a.sin() * 2.0, a.cos() * 0.5, 0.0]
            })
            .collect();
        let want = crate::project::project(&pts, &s, DepthMode::CameraZ);
        let got = project_with_matrix(&pts, &m, 8, 6, DepthMode::CameraZ);
        assert!(want.iter().any(|&d| d > 0.0));
        assert_eq!(to_u16(&want), to_u16(&got));
    }

    #[test]
    fn frame_errors_name_the_file() {
        let dir = crate::scratch::ScratchDir::new();
        let img = dir.path().join("a.png");
        let rgb = Rgb8 {
            width: 4,
            height: 2,
            data: vec![7; 24],
        };
        std::fs::write(&img, encode_rgb8(&rgb).unwrap()).unwrap();
        let store = StoreOptions {
            size: None,
            image_filter: ImageFilter::Bilinear,
            depth_resize: SparseResize::Nearest,
        };
        let mut f = FolderFrame {
            id: id("seq 0000000003 l"),
            image: img.clone(),
            size: (2, 4),
            intrinsics: [2.0, 2.0, 2.0, 1.0],
            depth: FolderDepth::None,
            calib: dir.path().join("calib.json"),
        };
        let s = prepare_folder_frame(&f, &store).unwrap();
        assert_eq!((s.width, s.height, s.depth), (4, 2, None));
        assert_eq!(s.image, rgb.data);
        f.size = (3, 4);
        let e = prepare_folder_frame(&f, &store).unwrap_err().to_string();
        assert!(e.contains("a.png") && e.contains("calib.json"), "{e}");
        f.size = (2, 4);
        let d8 = dir.path().join("d.png");
        std::fs::write(&d8, encode_rgb8(&rgb).unwrap()).unwrap();
        f.depth = FolderDepth::Png(d8);
        let e = prepare_folder_frame(&f, &store).unwrap_err().to_string();
        assert!(e.contains("d.png") && e.contains("16-bit"), "{e}");
        let d16 = dir.path().join("e.png");
        let g = Gray16 {
            width: 4,
            height: 3,
            data: vec![256; 12],
        };
        std::fs::write(&d16, encode_gray16(&g).unwrap()).unwrap();
        f.depth = FolderDepth::Png(d16);
        let e = prepare_folder_frame(&f, &store).unwrap_err().to_string();
        assert!(e.contains("e.png") && e.contains("depth map is 4x3"), "{e}");
        let bin = dir.path().join("s.bin");
        std::fs::write(&bin, [0u8; 17]).unwrap();
        f.depth = FolderDepth::Lidar {
            path: bin,
            matrix: [0.0; 12],
        };
        let e = prepare_folder_frame(&f, &store).unwrap_err().to_string();
        assert!(e.contains("s.bin") && e.contains("multiple of 16"), "{e}");
    }
}
