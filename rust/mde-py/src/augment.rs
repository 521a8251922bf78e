//! Augmentation configs (presets or dicts) and the loader's per-sample augmentation.

use mde_core::augment::{self, AugmentConfig, AugmentParams};
use mde_core::error::CoreError;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use crate::errors::{bad, err};

/// `None` → no augmentation; a str → a preset; a dict → JSON (with an optional "preset" base).
pub fn augment_config(py: Python<'_>, obj: Option<&Bound<'_, PyAny>>) -> PyResult<AugmentConfig> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(AugmentConfig::none());
    };
    if let Ok(s) = obj.cast::<PyString>() {
        let name = s.to_str()?;
        return AugmentConfig::preset(name).ok_or_else(|| {
            bad(format!(
                "augment must be one of {:?} or a dict, got {name:?}",
                AugmentConfig::PRESETS
            ))
        });
    }
    if obj.cast::<PyDict>().is_err() {
        return Err(bad(format!(
            "augment must be a preset name or a dict, got {}",
            obj.get_type().name()?
        )));
    }
    let json: String = py.import("json")?.call_method1("dumps", (obj,))?.extract()?;
    AugmentConfig::from_json(&json).map_err(err)
}

pub fn config_dict<'py>(py: Python<'py>, cfg: &AugmentConfig) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (cfg.to_json(),))
}

/// The configuration of a preset as a dict (`none`, `default`, `student`, `student-strong`).
#[pyfunction]
pub fn augment_preset<'py>(py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
    let c = AugmentConfig::preset(name).ok_or_else(|| {
        bad(format!(
            "unknown preset {name:?} (expected one of {:?})",
            AugmentConfig::PRESETS
        ))
    })?;
    config_dict(py, &c)
}

fn params_dict<'py>(py: Python<'py>, p: &AugmentParams) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("flip", p.flip)?;
    d.set_item("color", p.color)?;
    d.set_item("gamma", p.gamma)?;
    d.set_item("brightness", p.brightness)?;
    d.set_item("gain", p.gain.to_vec())?;
    d.set_item("saturation", p.saturation)?;
    d.set_item("crop", p.crop.is_some())?;
    d.set_item("crop_scale", p.crop_scale)?;
    match p.crop {
        Some(c) => d.set_item("crop_box", (c.top, c.left, c.height, c.width))?,
        None => d.set_item("crop_box", py.None())?,
    }
    d.set_item("rotate", p.angle != 0.0)?;
    d.set_item("angle", p.angle)?;
    d.set_item("depth_scale", p.depth_scale)?;
    let ops: Vec<(&str, f64)> = p.randaugment.iter().map(|o| (o.op.name(), o.arg)).collect();
    d.set_item("randaugment", ops)?;
    Ok(d)
}

/// The full configuration an `augment=` argument describes (None, a preset name or a dict), as
/// the loader resolves it: every key, validated.
#[pyfunction]
#[pyo3(name = "augment_config", signature = (config))]
pub fn augment_config_dict<'py>(
    py: Python<'py>,
    config: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let cfg = augment_config(py, config)?;
    config_dict(py, &cfg)
}

/// Augment one sample exactly as the loader would for `(seed, epoch, index)`:
/// returns (image float32 (3, H, W) in [0, 1], depth float32 (H, W), drawn parameters).
#[pyfunction]
#[pyo3(signature = (image, depth, config, seed, epoch, index, *, output_size = None))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
pub fn augment_sample<'py>(
    py: Python<'py>,
    image: PyReadonlyArray3<'py, u8>,
    depth: Option<PyReadonlyArray2<'py, f32>>,
    config: Option<&Bound<'py, PyAny>>,
    seed: u64,
    epoch: u64,
    index: u64,
    output_size: Option<(usize, usize)>,
) -> PyResult<(
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyDict>,
)> {
    let cfg = augment_config(py, config)?;
    let s = image.shape();
    if s[2] != 3 {
        return Err(bad(format!("image must be (H, W, 3) uint8, got {s:?}")));
    }
    let (h, w) = (s[0], s[1]);
    let (oh, ow) = output_size.unwrap_or((h, w));
    let img: Vec<u8> = image.as_array().iter().copied().collect();
    let dep: Option<Vec<f32>> = match &depth {
        Some(d) => {
            if d.shape() != [h, w] {
                return Err(bad(format!(
                    "depth must be (H, W) = ({h}, {w}), got {:?}",
                    d.shape()
                )));
            }
            Some(d.as_array().iter().copied().collect())
        }
        None => None,
    };
    let (oi, od, p) = py
        .detach(|| -> Result<_, CoreError> {
            let p = AugmentParams::draw(&cfg, &mut mde_core::rng::sample_rng(seed, epoch, index), h, w);
            let mut oi = vec![0f32; 3 * oh * ow];
            augment::augment_image(&img, h, w, oh, ow, &p, None, &mut oi)?;
            let mut od = vec![0f32; oh * ow];
            if let Some(d) = &dep {
                augment::augment_depth(d, h, w, oh, ow, &p, &mut od)?;
            }
            Ok((oi, od, p))
        })
        .map_err(err)?;
    Ok((
        Array3::from_shape_vec((3, oh, ow), oi).unwrap().into_pyarray(py),
        Array2::from_shape_vec((oh, ow), od).unwrap().into_pyarray(py),
        params_dict(py, &p)?,
    ))
}
