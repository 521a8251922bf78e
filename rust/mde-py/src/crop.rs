//! The evaluation crop boxes.

use mde_core::crop;
use pyo3::prelude::*;

use crate::errors::bad;

/// Crop boxes (top, bottom, left, right) for an H×W frame: name is garg, eigen or kb.
#[pyfunction]
pub fn crop_box(name: &str, height: usize, width: usize) -> PyResult<(usize, usize, usize, usize)> {
    let b = match name {
        "garg" => crop::garg(height, width),
        "eigen" => crop::eigen(height, width),
        "kb" => crop::kb(height, width)
            .ok_or_else(|| bad(format!("{height}x{width} is smaller than the KB crop 352x1216")))?,
        _ => return Err(bad(format!("crop must be garg, eigen or kb, got {name:?}"))),
    };
    Ok((b.top, b.bottom, b.left, b.right))
}
