//! What the columns of mde's shards are called and hold, and the schema-metadata keys that say
//! how to read them. Column layout is documented in docs/shards.md; plain pyarrow reads both
//! kinds of shard.
//!
//! * A **prepared** shard (`prepare-kitti`, one row per camera image): [`Sample`]'s fields, with
//!   `image` H·W·3 RGB bytes and, in labelled splits, `depth` H·W uint16 little-endian
//!   (metres·256, 0 = no measurement; null = no GT of this kind for the frame).
//! * A **pseudo-label** shard (one row per image, keyed like the source rows): `key`, `height`,
//!   `width`, `depth` (an H·W uint16 map in the encoding named by [`DEPTH_ENCODING_KEY`]) and,
//!   when confidences are written, `confidence` (H·W uint8, 0–255 for 0–1, a zstd frame of it
//!   when [`CONFIDENCE_ENCODING_KEY`] says [`ZSTD`](crate::shard::codec::ZSTD)).
//!
//! The writer's JSON provenance goes into the schema metadata under [`MDE_METADATA_KEY`].

use std::collections::HashMap;

use arrow_schema::{DataType, Field, Schema};

/// Version of the prepared-shard layout, recorded in every shard's and manifest's metadata.
pub const FORMAT_VERSION: u32 = 1;

/// Schema-metadata key of the writer's JSON provenance (split, options, mde version...).
pub const MDE_METADATA_KEY: &str = "mde";
/// Schema-metadata key naming how `depth` cells of a pseudo-label shard are laid out (see
/// [`DepthEncoding`](crate::shard::codec::DepthEncoding)); absent means raw.
pub const DEPTH_ENCODING_KEY: &str = "depth_encoding";
/// Schema-metadata key saying how `confidence` cells are stored; absent means raw H·W bytes.
pub const CONFIDENCE_ENCODING_KEY: &str = "confidence_encoding";
/// Schema-metadata key saying how `image` cells are stored; absent means raw H·W·3 bytes.
/// `zstd` (one zstd frame per cell, in a file without Arrow body compression) is read by the
/// loader only: the per-cell candidate of `tools/bench_loader.py`, which no mde writer
/// produces (docs/shards.md, "Random access").
pub const IMAGE_ENCODING_KEY: &str = "image_encoding";

/// Column names, shared by both shard kinds where they overlap.
pub mod col {
    pub const KEY: &str = "key";
    pub const DRIVE: &str = "drive";
    pub const FRAME: &str = "frame";
    pub const SIDE: &str = "side";
    pub const HEIGHT: &str = "height";
    pub const WIDTH: &str = "width";
    pub const NATIVE_HEIGHT: &str = "native_height";
    pub const NATIVE_WIDTH: &str = "native_width";
    pub const FX: &str = "fx";
    pub const FY: &str = "fy";
    pub const CX: &str = "cx";
    pub const CY: &str = "cy";
    pub const IMAGE: &str = "image";
    pub const DEPTH: &str = "depth";
    pub const CONFIDENCE: &str = "confidence";
}

/// One stored image (one camera of one frame) with its optional depth map: a row of a prepared
/// shard.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub key: String,
    pub drive: String,
    pub frame: i32,
    pub side: String,
    pub height: i32,
    pub width: i32,
    pub native_height: i32,
    pub native_width: i32,
    /// Intrinsics of the rectified camera at the stored size.
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// H·W·3 RGB, row-major.
    pub image: Vec<u8>,
    /// H·W metres·256 (0 = no measurement); `None` = no GT of this kind for the frame.
    pub depth: Option<Vec<u16>>,
}

/// The schema of a prepared split. `with_depth` is false for unlabeled splits.
pub fn sample_schema(with_depth: bool, metadata: HashMap<String, String>) -> Schema {
    let utf8 = |n| Field::new(n, DataType::Utf8, false);
    let int = |n| Field::new(n, DataType::Int32, false);
    let float = |n| Field::new(n, DataType::Float32, false);
    let mut fields = vec![
        utf8(col::KEY),
        utf8(col::DRIVE),
        int(col::FRAME),
        utf8(col::SIDE),
        int(col::HEIGHT),
        int(col::WIDTH),
        int(col::NATIVE_HEIGHT),
        int(col::NATIVE_WIDTH),
        float(col::FX),
        float(col::FY),
        float(col::CX),
        float(col::CY),
        Field::new(col::IMAGE, DataType::Binary, false),
    ];
    if with_depth {
        fields.push(Field::new(col::DEPTH, DataType::Binary, true));
    }
    Schema::new_with_metadata(fields, metadata)
}

/// The schema of a pseudo-label shard; `metadata` must already name the cell encodings.
pub fn pseudo_schema(with_confidence: bool, metadata: HashMap<String, String>) -> Schema {
    let mut fields = vec![
        Field::new(col::KEY, DataType::Utf8, false),
        Field::new(col::HEIGHT, DataType::Int32, false),
        Field::new(col::WIDTH, DataType::Int32, false),
        Field::new(col::DEPTH, DataType::Binary, false),
    ];
    if with_confidence {
        fields.push(Field::new(col::CONFIDENCE, DataType::Binary, false));
    }
    Schema::new_with_metadata(fields, metadata)
}

/// `schema` as an Arrow IPC stream with no record batches: the one form in which another Arrow
/// implementation (pyarrow's `ipc.open_stream(..).schema`) takes a schema from this crate, so a
/// Python writer of mde's layout cannot drift from [`sample_schema`] and [`pseudo_schema`].
pub fn schema_ipc_bytes(schema: &Schema) -> crate::error::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut w = arrow_ipc::writer::StreamWriter::try_new(&mut out, schema)
        .map_err(|e| crate::error::CoreError::Internal(format!("schema to IPC: {e}")))?;
    w.finish()
        .map_err(|e| crate::error::CoreError::Internal(format!("schema to IPC: {e}")))?;
    drop(w);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_bytes_read_back_as_the_schema() {
        for with_depth in [false, true] {
            let s = sample_schema(with_depth, HashMap::from([("mde".into(), "{}".into())]));
            let bytes = schema_ipc_bytes(&s).unwrap();
            let r = arrow_ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None).unwrap();
            assert_eq!(r.schema().as_ref(), &s);
            assert_eq!(r.count(), 0, "no record batches");
        }
    }
}
