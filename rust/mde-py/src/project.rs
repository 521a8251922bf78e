//! Lidar projection into a camera: from a date folder's calibration or an explicit matrix.

use std::path::PathBuf;

use mde_core::error::CoreError;
use mde_core::kitti::StereoCalib;
use mde_core::project::{self, DepthMode};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{bad, err};

fn parse_mode(mode: &str) -> PyResult<DepthMode> {
    DepthMode::parse(mode)
        .ok_or_else(|| bad(format!("depth mode must be 'camera_z' or 'velo_x', got {mode:?}")))
}

/// Project an (N, 4) scan into camera 2 or 3 of `date_dir`: an (H, W) float32 depth map (0 = none).
#[pyfunction]
#[pyo3(signature = (points, date_dir, camera, mode = "camera_z"))]
pub fn project_velodyne<'py>(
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
pub fn project_points<'py>(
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
    let (pts, rest) = flat.as_chunks::<4>();
    debug_assert!(rest.is_empty());
    let d = py.detach(|| project::project_with_matrix(pts, m.try_into().unwrap(), width, height, mode));
    Ok(Array2::from_shape_vec((height as usize, width as usize), d)
        .unwrap()
        .into_pyarray(py))
}
