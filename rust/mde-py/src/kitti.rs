//! KITTI files: calibration, velodyne scans, split lists and frame keys.

use std::path::PathBuf;

use mde_core::kitti::{CalibFile, FrameRef, StereoCalib};
use numpy::IntoPyArray;
use numpy::PyArray2;
use numpy::ndarray::Array2;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{bad, err};

/// Parse a calibration file into {key: list[float] | str}.
#[pyfunction]
pub fn read_calib<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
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
pub fn load_stereo_calib<'py>(
    py: Python<'py>,
    date_dir: PathBuf,
    camera: u8,
) -> PyResult<Bound<'py, PyDict>> {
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
pub fn read_velodyne<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let pts = py.detach(|| mde_core::kitti::read_velodyne(&path)).map_err(err)?;
    let n = pts.len();
    let flat: Vec<f32> = pts.into_iter().flatten().collect();
    Ok(Array2::from_shape_vec((n, 4), flat).unwrap().into_pyarray(py))
}

/// Read a split file (either line format) into canonical keys.
#[pyfunction]
pub fn read_split(py: Python<'_>, path: PathBuf) -> PyResult<Vec<String>> {
    let frames = py
        .detach(|| mde_core::kitti::layout::read_split(&path))
        .map_err(err)?;
    Ok(frames.iter().map(FrameRef::key).collect())
}

/// Canonicalise one split line, raising InputError on a malformed one.
#[pyfunction]
pub fn parse_key(line: &str) -> PyResult<String> {
    FrameRef::parse_line(line).map(|f| f.key()).map_err(bad)
}
