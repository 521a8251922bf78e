//! `mde._native`: a thin pyo3 layer over mde-core, one file per core module. Arguments are
//! turned into plain Rust data first, then the work runs with the GIL released (`py.detach`),
//! so worker threads never wait on the interpreter. This file only registers the functions.

mod augment;
mod crop;
mod errors;
mod folder;
mod image;
mod kitti;
mod loader;
mod prepare;
mod project;
mod pseudo;
mod resize;
mod shard;

use pyo3::prelude::*;

#[pymodule]
mod _native {
    #[pymodule_export]
    use super::augment::{augment_config_dict, augment_preset, augment_sample};
    #[pymodule_export]
    use super::crop::crop_box;
    #[pymodule_export]
    use super::folder::{FolderFrame, FolderPrepareWriter};
    #[pymodule_export]
    use super::image::{max_image_pixels, read_depth_png, read_rgb_png, write_png};
    #[pymodule_export]
    use super::kitti::{load_stereo_calib, parse_key, read_calib, read_split, read_velodyne};
    #[pymodule_export]
    use super::loader::{Loader, LoaderIterator};
    #[pymodule_export]
    use super::prepare::PrepareWriter;
    #[pymodule_export]
    use super::project::{project_points, project_velodyne};
    #[pymodule_export]
    use super::pseudo::{PseudoWriter, read_pseudo};
    #[pymodule_export]
    use super::resize::{resize_depth, resize_image};
    #[pymodule_export]
    use super::shard::{check_shard, prepared_schema_ipc, read_shard, shard_hashes_computed, verify_shard};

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
        // Tuples, as typed in _native.pyi (an array would arrive as a list).
        let triple = |a: [f64; 3]| (a[0], a[1], a[2]);
        m.add("imagenet_mean", triple(mde_core::augment::IMAGENET_MEAN))?;
        m.add("imagenet_std", triple(mde_core::augment::IMAGENET_STD))?;
        super::errors::register(m)
    }
}
