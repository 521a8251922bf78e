//! `mde._native`: a thin pyo3 layer over mde-core. Arguments are turned into plain Rust data
//! first, then the work runs with the GIL released (`py.detach`), so rayon workers never wait
//! on the interpreter.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use mde_core::crop;
use mde_core::error::CoreError;
use mde_core::image::{self, Gray16, Rgb8};
use mde_core::kitti::{CalibFile, FrameRef, StereoCalib};
use mde_core::prepare::{self, DepthSource, PrepareOptions};
use mde_core::project::{self, DepthMode};
use mde_core::resize::{self, ImageFilter, SparseResize};
use mde_core::shard::{self, BackgroundWriter, Compression, ShardWriter};

/// zstd level of `prepare-kitti` shards unless the caller picks one.
const PREPARE_ZSTD_LEVEL: i32 = 1;
use numpy::ndarray::{Array2, Array3};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyFileNotFoundError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

mod loader;

create_exception!(_native, MdeError, PyException, "Base class of mde's errors.");
create_exception!(
    _native,
    KittiFormatError,
    MdeError,
    "Malformed KITTI input (calibration, scan, PNG, split)."
);
create_exception!(
    _native,
    ShardError,
    MdeError,
    "A shard that cannot be written or read back."
);

fn err(e: CoreError) -> PyErr {
    let msg = e.to_string();
    match e {
        CoreError::NotFound { .. } => PyFileNotFoundError::new_err(msg),
        CoreError::Invalid(_) => PyValueError::new_err(msg),
        CoreError::Format { .. } => KittiFormatError::new_err(msg),
        CoreError::Shard { .. } => ShardError::new_err(msg),
        CoreError::Io { .. } => MdeError::new_err(msg),
    }
}

fn bad(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

fn pool(workers: usize) -> PyResult<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(workers.max(1))
        .thread_name(|i| format!("mde-worker-{i}"))
        .build()
        .map_err(|e| bad(format!("cannot start {workers} worker threads: {e}")))
}

/// Parse a calibration file into {key: list[float] | str}.
#[pyfunction]
fn read_calib<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let c = py.detach(|| CalibFile::read(&path)).map_err(err)?;
    let d = PyDict::new(py);
    for (k, v) in &c.numeric {
        d.set_item(k, v.clone())?;
    }
    for (k, v) in &c.text {
        d.set_item(k, v)?;
    }
    Ok(d)
}

/// The calibration of one date folder for camera 2 or 3.
#[pyfunction]
fn load_stereo_calib<'py>(py: Python<'py>, date_dir: PathBuf, camera: u8) -> PyResult<Bound<'py, PyDict>> {
    let c = py.detach(|| StereoCalib::load(&date_dir, camera)).map_err(err)?;
    let d = PyDict::new(py);
    let mat = |v: &[f64], r: usize, cols: usize| Array2::from_shape_vec((r, cols), v.to_vec()).unwrap();
    d.set_item("p_rect", mat(&c.p_rect, 3, 4).into_pyarray(py))?;
    d.set_item("r_rect", mat(&c.r_rect, 3, 3).into_pyarray(py))?;
    d.set_item("r_velo", mat(&c.r_velo, 3, 3).into_pyarray(py))?;
    d.set_item("t_velo", c.t_velo.to_vec())?;
    d.set_item("velo_to_image", mat(&c.velo_to_image(), 3, 4).into_pyarray(py))?;
    d.set_item("width", c.width)?;
    d.set_item("height", c.height)?;
    d.set_item("intrinsics", c.intrinsics().to_vec())?;
    d.set_item("baseline_to_cam0", c.baseline_to_cam0)?;
    Ok(d)
}

/// Read a velodyne scan as an (N, 4) float32 array (x, y, z, reflectance).
#[pyfunction]
fn read_velodyne<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let pts = py.detach(|| mde_core::kitti::read_velodyne(&path)).map_err(err)?;
    let n = pts.len();
    let flat: Vec<f32> = pts.into_iter().flatten().collect();
    Ok(Array2::from_shape_vec((n, 4), flat).unwrap().into_pyarray(py))
}

fn parse_mode(mode: &str) -> PyResult<DepthMode> {
    DepthMode::parse(mode)
        .ok_or_else(|| bad(format!("depth mode must be 'camera_z' or 'velo_x', got {mode:?}")))
}

/// Project an (N, 4) scan into camera 2 or 3 of `date_dir`: an (H, W) float32 depth map (0 = none).
#[pyfunction]
#[pyo3(signature = (points, date_dir, camera, mode = "camera_z"))]
fn project_velodyne<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    date_dir: PathBuf,
    camera: u8,
    mode: &str,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let mode = parse_mode(mode)?;
    if points.shape()[1] < 3 {
        return Err(bad(format!("points must be (N, 4), got {:?}", points.shape())));
    }
    let arr = points.as_array();
    let pts: Vec<[f32; 4]> = arr
        .rows()
        .into_iter()
        .map(|r| [r[0], r[1], r[2], if r.len() > 3 { r[3] } else { 0.0 }])
        .collect();
    let (d, w, h) = py
        .detach(|| -> Result<_, CoreError> {
            let c = StereoCalib::load(&date_dir, camera)?;
            Ok((
                project::project(&pts, &c, mode),
                c.width as usize,
                c.height as usize,
            ))
        })
        .map_err(err)?;
    Ok(Array2::from_shape_vec((h, w), d).unwrap().into_pyarray(py))
}

/// Project with an explicit calibration, timing-friendly: no file I/O inside.
#[pyfunction]
#[pyo3(signature = (points, velo_to_image, width, height, mode = "camera_z"))]
fn project_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    velo_to_image: PyReadonlyArray2<'py, f64>,
    width: u32,
    height: u32,
    mode: &str,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let mode = parse_mode(mode)?;
    let m = velo_to_image
        .as_slice()
        .map_err(|_| bad("velo_to_image must be a contiguous (3, 4) float64 array"))?;
    if m.len() != 12 {
        return Err(bad("velo_to_image must be (3, 4)"));
    }
    let flat = points
        .as_slice()
        .map_err(|_| bad("points must be a contiguous (N, 4) float32 array"))?;
    if points.shape()[1] != 4 {
        return Err(bad(format!("points must be (N, 4), got {:?}", points.shape())));
    }
    let pts: &[[f32; 4]] = bytemuck_cast(flat);
    let d = py.detach(|| project::project_with_matrix(pts, m.try_into().unwrap(), width, height, mode));
    Ok(Array2::from_shape_vec((height as usize, width as usize), d)
        .unwrap()
        .into_pyarray(py))
}

fn bytemuck_cast(flat: &[f32]) -> &[[f32; 4]] {
    // SAFETY-free reinterpretation: chunk the slice into arrays.
    let (chunks, rest) = flat.as_chunks::<4>();
    debug_assert!(rest.is_empty());
    chunks
}

/// Decode an 8-bit PNG as (H, W, 3) uint8 RGB.
#[pyfunction]
fn read_rgb_png<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let img = py.detach(|| image::read_rgb8(&path)).map_err(err)?;
    Ok(
        Array3::from_shape_vec((img.height as usize, img.width as usize, 3), img.data)
            .unwrap()
            .into_pyarray(py),
    )
}

/// Decode a 16-bit greyscale PNG as (H, W) uint16 (KITTI depth: metres × 256).
#[pyfunction]
fn read_depth_png<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<u16>>> {
    let g = py.detach(|| image::read_gray16(&path)).map_err(err)?;
    Ok(
        Array2::from_shape_vec((g.height as usize, g.width as usize), g.data)
            .unwrap()
            .into_pyarray(py),
    )
}

/// Write (H, W, 3) uint8 as RGB PNG or (H, W) uint16 as 16-bit grey PNG, atomically.
#[pyfunction]
fn write_png(py: Python<'_>, path: PathBuf, array: &Bound<'_, PyUntypedArray>) -> PyResult<()> {
    let shape = array.shape().to_vec();
    let bytes = if let Ok(a) = array.cast::<PyArray3<u8>>() {
        if shape[2] != 3 {
            return Err(bad(format!("uint8 images must be (H, W, 3), got {shape:?}")));
        }
        let data = a.readonly().as_array().iter().copied().collect();
        let img = Rgb8 {
            width: shape[1] as u32,
            height: shape[0] as u32,
            data,
        };
        py.detach(|| image::encode_rgb8(&img)).map_err(err)?
    } else if let Ok(a) = array.cast::<PyArray2<u16>>() {
        let data = a.readonly().as_array().iter().copied().collect();
        let g = Gray16 {
            width: shape[1] as u32,
            height: shape[0] as u32,
            data,
        };
        py.detach(|| image::encode_gray16(&g)).map_err(err)?
    } else {
        return Err(bad(format!(
            "write_png takes (H, W, 3) uint8 or (H, W) uint16, got {shape:?} {}",
            array.dtype()
        )));
    };
    py.detach(|| image::write_atomic(&path, &bytes)).map_err(err)
}

fn parse_filter(s: &str) -> PyResult<ImageFilter> {
    ImageFilter::parse(s).ok_or_else(|| bad(format!("image filter must be 'bilinear' or 'area', got {s:?}")))
}

fn parse_sparse(s: &str) -> PyResult<SparseResize> {
    SparseResize::parse(s).ok_or_else(|| bad(format!("depth resize must be 'nearest' or 'min', got {s:?}")))
}

/// Resize an (H, W, 3) uint8 image with an antialiased filter.
#[pyfunction]
#[pyo3(signature = (image, height, width, filter = "bilinear"))]
fn resize_image<'py>(
    py: Python<'py>,
    image: PyReadonlyArray3<'py, u8>,
    height: u32,
    width: u32,
    filter: &str,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let f = parse_filter(filter)?;
    let s = image.shape();
    if s[2] != 3 {
        return Err(bad(format!("image must be (H, W, 3), got {s:?}")));
    }
    let img = Rgb8 {
        width: s[1] as u32,
        height: s[0] as u32,
        data: image.as_array().iter().copied().collect(),
    };
    let out = py
        .detach(|| resize::resize_rgb8(&img, width, height, f))
        .map_err(err)?;
    Ok(
        Array3::from_shape_vec((height as usize, width as usize, 3), out.data)
            .unwrap()
            .into_pyarray(py),
    )
}

fn resize_sparse_array<'py, T>(
    py: Python<'py>,
    a: &Bound<'py, PyArray2<T>>,
    (width, height): (usize, usize),
    mode: SparseResize,
) -> PyResult<Bound<'py, PyUntypedArray>>
where
    T: numpy::Element + Copy + PartialOrd + Default + Send + Sync,
{
    let (h, w) = (a.shape()[0], a.shape()[1]);
    let v: Vec<T> = a.readonly().as_array().iter().copied().collect();
    let out = py
        .detach(|| resize::resize_sparse(&v, w, h, width, height, mode))
        .map_err(err)?;
    let arr = Array2::from_shape_vec((height, width), out)
        .unwrap()
        .into_pyarray(py);
    Ok(arr.into_any().cast_into().unwrap())
}

/// Resize a sparse depth map (float32 metres or uint16 KITTI units) without blending values.
#[pyfunction]
#[pyo3(signature = (depth, height, width, mode = "nearest"))]
fn resize_depth<'py>(
    py: Python<'py>,
    depth: &Bound<'py, PyUntypedArray>,
    height: usize,
    width: usize,
    mode: &str,
) -> PyResult<Bound<'py, PyUntypedArray>> {
    let m = parse_sparse(mode)?;
    let s = depth.shape().to_vec();
    if s.len() != 2 {
        return Err(bad(format!("depth must be (H, W), got {s:?}")));
    }
    if let Ok(a) = depth.cast::<PyArray2<f32>>() {
        resize_sparse_array(py, a, (width, height), m)
    } else if let Ok(a) = depth.cast::<PyArray2<u16>>() {
        resize_sparse_array(py, a, (width, height), m)
    } else {
        Err(bad(format!(
            "depth must be float32 or uint16, got {}",
            depth.dtype()
        )))
    }
}

/// Crop boxes (top, bottom, left, right) for an H×W frame: name is garg, eigen or kb.
#[pyfunction]
fn crop_box(name: &str, height: usize, width: usize) -> PyResult<(usize, usize, usize, usize)> {
    let b = match name {
        "garg" => crop::garg(height, width),
        "eigen" => crop::eigen(height, width),
        "kb" => crop::kb(height, width)
            .ok_or_else(|| bad(format!("{height}x{width} is smaller than the KB crop 352x1216")))?,
        _ => return Err(bad(format!("crop must be garg, eigen or kb, got {name:?}"))),
    };
    Ok((b.top, b.bottom, b.left, b.right))
}

/// Read a split file (either line format) into canonical keys.
#[pyfunction]
fn read_split(py: Python<'_>, path: PathBuf) -> PyResult<Vec<String>> {
    let frames = py
        .detach(|| mde_core::kitti::layout::read_split(&path))
        .map_err(err)?;
    Ok(frames.iter().map(FrameRef::key).collect())
}

/// Canonicalise one split line, raising ValueError on a malformed one.
#[pyfunction]
fn parse_key(line: &str) -> PyResult<String> {
    FrameRef::parse_line(line).map(|f| f.key()).map_err(bad)
}

/// Rows in a shard after reading every record batch (raises ShardError when truncated/corrupt).
#[pyfunction]
fn verify_shard(py: Python<'_>, path: PathBuf) -> PyResult<usize> {
    py.detach(|| shard::verify(&path)).map_err(err)
}

/// Writes one prepared shard: frames go in by key, are decoded/projected/resized in parallel
/// in Rust, and land in `path` only when `finish()` succeeds.
#[pyclass(module = "mde._native")]
struct PrepareWriter {
    writer: Mutex<Option<BackgroundWriter>>,
    options: PrepareOptions,
    pool: rayon::ThreadPool,
}

#[pymethods]
impl PrepareWriter {
    #[new]
    #[pyo3(signature = (path, raw_root, depth = "none", *, annotated_root = None, size = None,
                        image_filter = "bilinear", depth_resize = "nearest", missing_depth_is_null = false,
                        compression = "zstd", compression_level = None, metadata = None, workers = 1,
                        batch_rows = 16))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        path: PathBuf,
        raw_root: PathBuf,
        depth: &str,
        annotated_root: Option<PathBuf>,
        size: Option<(u32, u32)>,
        image_filter: &str,
        depth_resize: &str,
        missing_depth_is_null: bool,
        compression: &str,
        compression_level: Option<i32>,
        metadata: Option<HashMap<String, String>>,
        workers: usize,
        batch_rows: usize,
    ) -> PyResult<Self> {
        if batch_rows == 0 {
            return Err(bad("batch_rows must be positive"));
        }
        let depth = DepthSource::parse(depth).ok_or_else(|| {
            bad(format!(
                "depth must be none, annotated, camera_z or velo_x, got {depth:?}"
            ))
        })?;
        if let Some((h, w)) = size
            && (h == 0 || w == 0)
        {
            return Err(bad(format!("size must be positive, got {h}x{w}")));
        }
        let compression = Compression::parse(compression).ok_or_else(|| {
            bad(format!(
                "compression must be zstd, lz4 or none, got {compression:?}"
            ))
        })?;
        let options = PrepareOptions {
            raw_root,
            annotated_root,
            depth,
            size,
            image_filter: parse_filter(image_filter)?,
            depth_resize: parse_sparse(depth_resize)?,
            missing_depth_is_null,
        };
        let schema = shard::sample_schema(depth != DepthSource::None, metadata.unwrap_or_default());
        // Camera frames are noise-rich: zstd 1 stores them ~3% larger than zstd 3 at ~3x the speed.
        let level = match (compression, compression_level) {
            (Compression::Zstd, None) => Some(PREPARE_ZSTD_LEVEL),
            (_, l) => l,
        };
        let w = ShardWriter::create_with_level(&path, schema, compression, level).map_err(err)?;
        Ok(Self {
            writer: Mutex::new(Some(BackgroundWriter::new(w, batch_rows))),
            options,
            pool: pool(workers)?,
        })
    }

    /// Prepare and append these frames (canonical keys); rows are stored in record batches of
    /// `batch_rows`. Returns the keys whose depth came out null (missing annotated GT).
    fn add(&self, py: Python<'_>, keys: Vec<String>) -> PyResult<Vec<String>> {
        let frames = keys
            .iter()
            .map(|k| FrameRef::parse_line(k).map_err(bad))
            .collect::<PyResult<Vec<_>>>()?;
        py.detach(|| -> Result<Vec<String>, CoreError> {
            let mut guard = self.writer.lock().unwrap();
            let w = guard
                .as_mut()
                .ok_or_else(|| CoreError::Invalid("writer already finished".into()))?;
            let calibs = prepare::load_calibs(&self.options.raw_root, &frames)?;
            // Small groups keep the writer thread (encoding, compression) busy alongside the
            // pool instead of idle until the end; the file's batches do not depend on this.
            let group = 2 * self.pool.current_num_threads();
            let mut nulls = Vec::new();
            for chunk in frames.chunks(group) {
                let samples = prepare::prepare_frames(chunk, &calibs, &self.options, &self.pool)?;
                if self.options.depth != DepthSource::None {
                    nulls.extend(
                        samples
                            .iter()
                            .filter(|s| s.depth.is_none())
                            .map(|s| s.key.clone()),
                    );
                }
                w.write(samples)?;
            }
            Ok(nulls)
        })
        .map_err(err)
    }

    /// Finish the file (footer, fsync, rename). Returns the number of rows.
    fn finish(&self, py: Python<'_>) -> PyResult<usize> {
        let w = self
            .writer
            .lock()
            .unwrap()
            .take()
            .ok_or_else(|| bad("writer already finished"))?;
        py.detach(|| w.finish()).map_err(err)
    }

    /// Drop the temporary file without writing anything under the final name.
    fn abort(&self) {
        self.writer.lock().unwrap().take();
    }

    #[getter]
    fn rows(&self) -> usize {
        self.writer.lock().unwrap().as_ref().map_or(0, |w| w.rows())
    }
}

/// Read every row of a prepared shard (for tests and tools; training uses the loader).
#[pyfunction]
fn read_shard<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyList>> {
    let rows = py.detach(|| shard::read_samples(&path)).map_err(err)?;
    let out = PyList::empty(py);
    for r in rows {
        let d = PyDict::new(py);
        d.set_item("key", &r.key)?;
        d.set_item("height", r.height)?;
        d.set_item("width", r.width)?;
        let (h, w) = (r.height as usize, r.width as usize);
        d.set_item(
            "image",
            Array3::from_shape_vec((h, w, 3), r.image)
                .unwrap()
                .into_pyarray(py),
        )?;
        match r.depth {
            Some(v) => d.set_item(
                "depth",
                Array2::from_shape_vec((h, w), v).unwrap().into_pyarray(py),
            )?,
            None => d.set_item("depth", py.None())?,
        }
        out.append(d)?;
    }
    Ok(out)
}

#[pymodule]
mod _native {
    #[pymodule_export]
    use super::loader::{Loader, LoaderIterator, PseudoWriter, augment_preset, augment_sample, read_pseudo};
    #[pymodule_export]
    use super::{
        KittiFormatError, MdeError, PrepareWriter, ShardError, crop_box, load_stereo_calib, parse_key,
        project_points, project_velodyne, read_calib, read_depth_png, read_rgb_png, read_shard, read_split,
        read_velodyne, resize_depth, resize_image, verify_shard, write_png,
    };

    #[pymodule_init]
    fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
        use pyo3::types::PyModuleMethods;
        m.add("__version__", env!("CARGO_PKG_VERSION"))?;
        m.add(
            "build_profile",
            if cfg!(debug_assertions) {
                "debug"
            } else {
                "release"
            },
        )?;
        m.add("shard_format_version", mde_core::shard::FORMAT_VERSION)?;
        Ok(())
    }
}
