//! PNG decoding and atomic PNG writing.

use std::path::PathBuf;

use mde_core::image::{self, Gray16, Rgb8};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{bad, err};

/// Decode an 8-bit PNG as (H, W, 3) uint8 RGB.
#[pyfunction]
pub fn read_rgb_png<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let img = py.detach(|| image::read_rgb8(&path)).map_err(err)?;
    Ok(
        Array3::from_shape_vec((img.height as usize, img.width as usize, 3), img.data)
            .unwrap()
            .into_pyarray(py),
    )
}

/// Decode a 16-bit greyscale PNG as (H, W) uint16 (KITTI depth: metres × 256).
#[pyfunction]
pub fn read_depth_png<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<u16>>> {
    let g = py.detach(|| image::read_gray16(&path)).map_err(err)?;
    Ok(
        Array2::from_shape_vec((g.height as usize, g.width as usize), g.data)
            .unwrap()
            .into_pyarray(py),
    )
}

/// Write (H, W, 3) uint8 as RGB PNG or (H, W) uint16 as 16-bit grey PNG, atomically.
#[pyfunction]
pub fn write_png(py: Python<'_>, path: PathBuf, array: &Bound<'_, PyUntypedArray>) -> PyResult<()> {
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

/// The most pixels a decoded image may declare (`MDE_MAX_IMAGE_PIXELS`, default 2^26): the PNG
/// reader's limit, which the Pillow readers use too.
#[pyfunction]
pub fn max_image_pixels() -> PyResult<u64> {
    image::max_image_pixels().map_err(err)
}
