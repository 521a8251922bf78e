//! The on-disk format of mde's datasets: Arrow IPC shard files and the manifest that lists them.
//! Everything that fixes a byte on disk is defined here and nowhere else; the loader and the
//! pseudo-label writer consume it.
//!
//! * [`schema`]: column names and types of prepared and pseudo-label shards, schema-metadata
//!   keys, [`FORMAT_VERSION`].
//! * [`codec`]: the depth / confidence cell codecs of pseudo-label shards.
//! * [`naming`]: file names inside a split directory.
//! * [`manifest`]: `manifest.json`, typed and validated.
//! * [`writer`]: one shard under a temporary name, fsynced and renamed.
//! * [`background`]: the one writer thread of every shard kind (prepared rows, pseudo-labels).
//! * [`integrity`]: a shard against its manifest entry (size, sha256 once per process, rows).
//! * [`reader`]: verification, metadata, prepared rows.

pub mod background;
pub mod codec;
pub mod integrity;
pub mod manifest;
pub mod naming;
pub mod reader;
pub mod schema;
pub mod writer;

pub use background::{BackgroundWriter, SampleBatcher, Sink};
pub use manifest::Manifest;
pub use reader::{batch_to_samples, read_metadata, read_samples, verify};
pub use schema::{FORMAT_VERSION, Sample, pseudo_schema, sample_schema, schema_ipc_bytes};
pub use writer::{Compression, ShardWriter, samples_to_batch};

#[cfg(test)]
mod tests;
