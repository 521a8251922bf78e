//! mde-core: the pure-Rust data core of mde.
//!
//! Data flows `kitti → project → resize/crop → shard`, and later `loader`. Nothing here links
//! Python, so `cargo test -p mde-core` needs no interpreter; `rust/mde-py` is a thin binding.

pub mod augment;
pub mod crop;
pub mod error;
pub mod image;
pub mod kitti;
pub mod loader;
pub mod parallel;
pub mod prepare;
pub mod project;
pub mod pseudo;
pub mod resize;
pub mod rng;
#[doc(hidden)]
pub mod scratch;
pub mod shard;

pub use error::{CoreError, Result};
