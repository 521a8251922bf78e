//! One stored sample per camera image: decode, project or read GT, resize, package as a
//! `Sample`. Frames are processed in parallel on a rayon pool; [`PrepareWriter`] writes a whole
//! prepared shard of KITTI frames with them, [`folder::FolderWriter`] one of a generic folder
//! layout's frames (the same decode, projection, resize and packing: [`store_sample`]).

pub mod folder;
mod writer;

pub use writer::{PrepareWriter, SampleShardWriter};

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::error::{CoreError, Result};
use crate::image::Rgb8;
use crate::image::{read_gray16, read_rgb8};
use crate::kitti::{FrameRef, StereoCalib, read_velodyne};
use crate::project::{DepthMode, project, to_u16};
use crate::resize::{ImageFilter, SparseResize, resize_rgb8, resize_sparse};
use crate::shard::Sample;

/// zstd level of prepared shards unless the caller picks one. Camera frames are noise-rich:
/// zstd 1 stores them ~3% larger than zstd 3 at ~3x the speed.
pub const PREPARE_ZSTD_LEVEL: i32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthSource {
    /// No depth column (unlabeled split).
    None,
    /// Project the velodyne scan.
    Velodyne(DepthMode),
    /// KITTI's annotated ("improved") depth PNGs.
    Annotated,
}

impl DepthSource {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Self::None),
            "annotated" => Some(Self::Annotated),
            other => DepthMode::parse(other.trim_start_matches("velodyne_")).map(Self::Velodyne),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Annotated => "annotated",
            Self::Velodyne(DepthMode::CameraZ) => "velodyne_camera_z",
            Self::Velodyne(DepthMode::VeloX) => "velodyne_velo_x",
        }
    }
}

#[derive(Debug, Clone)]
pub struct PrepareOptions {
    pub raw_root: PathBuf,
    pub annotated_root: Option<PathBuf>,
    pub depth: DepthSource,
    /// Stored (height, width); `None` keeps the native size (test GT).
    pub size: Option<(u32, u32)>,
    pub image_filter: ImageFilter,
    pub depth_resize: SparseResize,
    /// Store a null depth when annotated GT is missing instead of failing (the 45 Eigen test
    /// frames without improved GT must be reported, never zero-filled).
    pub missing_depth_is_null: bool,
}

impl PrepareOptions {
    pub fn store(&self) -> StoreOptions {
        StoreOptions {
            size: self.size,
            image_filter: self.image_filter,
            depth_resize: self.depth_resize,
        }
    }
}

/// How a decoded frame is stored: its size and the resize of image and depth.
#[derive(Debug, Clone, Copy)]
pub struct StoreOptions {
    /// Stored (height, width); `None` keeps the native size (test GT).
    pub size: Option<(u32, u32)>,
    pub image_filter: ImageFilter,
    pub depth_resize: SparseResize,
}

/// What names a stored row.
#[derive(Debug, Clone)]
pub struct RowId {
    pub key: String,
    pub drive: String,
    pub frame: i32,
    pub side: String,
}

/// Resize a decoded frame (image and its native-size depth) to the stored size, scale the
/// native intrinsics `[fx, fy, cx, cy]` with it, and package the row.
pub fn store_sample(
    id: RowId,
    img: &Rgb8,
    depth: Option<Vec<u16>>,
    intrinsics: [f64; 4],
    o: &StoreOptions,
) -> Result<Sample> {
    let (nw, nh) = (img.width as usize, img.height as usize);
    let [fx, fy, cx, cy] = intrinsics;
    let (h, w) = o.size.unwrap_or((nh as u32, nw as u32));
    let (sx, sy) = (w as f64 / nw as f64, h as f64 / nh as f64);
    let image = resize_rgb8(img, w, h, o.image_filter)?;
    let depth = match depth {
        Some(d) if (w as usize, h as usize) != (nw, nh) => {
            Some(resize_sparse(&d, nw, nh, w as usize, h as usize, o.depth_resize)?)
        }
        other => other,
    };
    Ok(Sample {
        key: id.key,
        drive: id.drive,
        frame: id.frame,
        side: id.side,
        height: h as i32,
        width: w as i32,
        native_height: nh as i32,
        native_width: nw as i32,
        fx: (fx * sx) as f32,
        fy: (fy * sy) as f32,
        cx: (cx * sx) as f32,
        cy: (cy * sy) as f32,
        image: image.data,
        depth,
    })
}

/// Calibration per (date, camera), loaded once; errors name the calibration file.
pub fn load_calibs(raw: &Path, frames: &[FrameRef]) -> Result<HashMap<(String, u8), StereoCalib>> {
    let mut out = HashMap::new();
    for f in frames {
        let k = (f.date().to_string(), f.side.camera());
        if !out.contains_key(&k) {
            out.insert(k.clone(), StereoCalib::load(&f.date_dir(raw), k.1)?);
        }
    }
    Ok(out)
}

pub fn prepare_frame(f: &FrameRef, calib: &StereoCalib, o: &PrepareOptions) -> Result<Sample> {
    let img_path = f.image_path(&o.raw_root);
    let img = read_rgb8(&img_path)?;
    if (img.width, img.height) != (calib.width, calib.height) {
        return Err(CoreError::format(
            &img_path,
            format!(
                "image is {}x{} but the calibration (S_rect_02 in {}) says {}x{}",
                img.width,
                img.height,
                f.date_dir(&o.raw_root).join("calib_cam_to_cam.txt").display(),
                calib.width,
                calib.height
            ),
        ));
    }
    let (nw, nh) = (img.width as usize, img.height as usize);
    let depth: Option<Vec<u16>> = match o.depth {
        DepthSource::None => None,
        DepthSource::Velodyne(mode) => {
            let pts = read_velodyne(&f.velodyne_path(&o.raw_root))?;
            Some(to_u16(&project(&pts, calib, mode)))
        }
        DepthSource::Annotated => {
            let root = o.annotated_root.as_ref().ok_or_else(|| {
                CoreError::Invalid("annotated depth requested but no annotated root given".into())
            })?;
            match f.annotated_path(root) {
                Some(p) => {
                    let g = read_gray16(&p)?;
                    if (g.width as usize, g.height as usize) != (nw, nh) {
                        return Err(CoreError::format(
                            &p,
                            format!("depth map is {}x{} but its image is {nw}x{nh}", g.width, g.height),
                        ));
                    }
                    Some(g.data)
                }
                None if o.missing_depth_is_null => None,
                None => {
                    return Err(CoreError::NotFound {
                        path: root.join("{train,val}").join(f.drive_name()).join(format!(
                            "proj_depth/groundtruth/image_0{}/{:010}.png",
                            f.side.camera(),
                            f.frame
                        )),
                    });
                }
            }
        }
    };
    let id = RowId {
        key: f.key(),
        drive: f.drive.clone(),
        frame: f.frame as i32,
        side: f.side.letter().to_string(),
    };
    store_sample(id, &img, depth, calib.intrinsics(), &o.store())
}

/// Prepare frames in order on `pool`. The first error (in frame order) is returned.
pub fn prepare_frames(
    frames: &[FrameRef],
    calibs: &HashMap<(String, u8), StereoCalib>,
    o: &PrepareOptions,
    pool: &rayon::ThreadPool,
) -> Result<Vec<Sample>> {
    pool.install(|| {
        frames
            .par_iter()
            .map(|f| {
                let c = calibs
                    .get(&(f.date().to_string(), f.side.camera()))
                    .ok_or_else(|| CoreError::Invalid(format!("no calibration loaded for {}", f.key())))?;
                prepare_frame(f, c, o)
            })
            .collect()
    })
}
