//! Antialiased image resizing and value-preserving sparse depth resizing.

use mde_core::image::Rgb8;
use mde_core::resize::{self, ImageFilter, SparseResize};
use numpy::ndarray::{Array2, Array3};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray3, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::{bad, err};

pub fn parse_filter(s: &str) -> PyResult<ImageFilter> {
    ImageFilter::parse(s).ok_or_else(|| bad(format!("image filter must be 'bilinear' or 'area', got {s:?}")))
}

pub fn parse_sparse(s: &str) -> PyResult<SparseResize> {
    SparseResize::parse(s).ok_or_else(|| bad(format!("depth resize must be 'nearest' or 'min', got {s:?}")))
}

/// Resize an (H, W, 3) uint8 image with an antialiased filter.
#[pyfunction]
#[pyo3(signature = (image, height, width, filter = "bilinear"))]
pub fn resize_image<'py>(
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
pub fn resize_depth<'py>(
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
