//! Pseudo-label shards: one row per image, keyed like the source rows.
//!
//! Schema: `key: utf8`, `height: int32`, `width: int32`, `depth: binary` (H·W uint16 LE,
//! metres·256, 0 = invalid) and, when confidences are written, `confidence: binary` (H·W uint8,
//! 0–255 for 0–1). The caller's JSON provenance goes into the schema metadata under `"mde"`.
//! Files are written through [`ShardWriter`]: temporary name, footer, fsync, rename.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, Int32Array, RecordBatch, StringArray};
use arrow_buffer::{Buffer, OffsetBuffer};
use arrow_ipc::reader::FileReader;
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::error::{CoreError, Result};
use crate::shard::{Compression, ShardWriter};

/// Metres → KITTI units: `round(d·256)` (half away from zero) clamped to [1, 65535] for finite
/// d > 0, else 0. Branch-free and without libm (`round` is a call on baseline x86_64), so a
/// whole map vectorises: d·256 is exact, and below 65536 so is adding 0.5, so truncation gives
/// exactly floor(d·256 + 0.5).
#[inline]
pub fn quantize_depth(d: f32) -> u16 {
    let q = (((d * 256.0).min(65535.0) + 0.5) as u16).max(1);
    if d.is_finite() && d > 0.0 { q } else { 0 }
}

/// Schema-metadata key naming how `depth` cells are laid out; absent means [`RAW`].
pub const DEPTH_ENCODING_KEY: &str = "depth_encoding";
/// H·W uint16 little-endian, as in prepared shards (files written before encodings existed).
pub const RAW: &str = "raw";
/// The H·W uint16 map with each row replaced by its difference to the row above (wrapping;
/// the first row as is), stored as two byte planes: all low bytes, then all high bytes.
/// Smooth depth turns into long runs of small values that zstd packs below a 16-bit PNG, at a
/// fraction of its cost; decoding is two numpy lines (docs/training.md).
pub const VDELTA_BYTEPLANES: &str = "vdelta_byteplanes";

/// Whether a shard's [`DEPTH_ENCODING_KEY`] metadata value says its `depth` cells are
/// [`VDELTA_BYTEPLANES`] (false: raw uint16). An unknown name is an error: a newer mde wrote it.
pub fn depth_is_encoded(encoding: Option<&str>) -> std::result::Result<bool, String> {
    match encoding {
        None | Some(RAW) => Ok(false),
        Some(VDELTA_BYTEPLANES) => Ok(true),
        Some(other) => Err(format!(
            "unknown depth encoding {other:?} (written by a newer mde?)"
        )),
    }
}

/// Encode one H·W map as [`VDELTA_BYTEPLANES`] into `out` (exactly 2·H·W bytes).
pub fn encode_vdelta_planes(q: &[u16], width: usize, out: &mut [u8]) {
    let n = q.len();
    assert_eq!(out.len(), 2 * n, "encoded cell size");
    let (lo, hi) = out.split_at_mut(n);
    for i in 0..n {
        // The first row is its difference to a row of zeros.
        let d = q[i].wrapping_sub(if i >= width { q[i - width] } else { 0 });
        lo[i] = d as u8;
        hi[i] = (d >> 8) as u8;
    }
}

/// Decode a [`VDELTA_BYTEPLANES`] cell of an H·W map into `out`.
pub fn decode_vdelta_planes(bytes: &[u8], height: usize, width: usize, out: &mut Vec<u16>) -> Result<()> {
    let n = height * width;
    if bytes.len() != 2 * n {
        return Err(CoreError::Invalid(format!(
            "encoded depth has {} bytes for {height}x{width} (expected {})",
            bytes.len(),
            2 * n
        )));
    }
    let (lo, hi) = bytes.split_at(n);
    out.clear();
    out.resize(n, 0);
    for i in 0..n {
        let d = lo[i] as u16 | (hi[i] as u16) << 8;
        out[i] = d.wrapping_add(if i >= width { out[i - width] } else { 0 });
    }
    Ok(())
}

/// Confidence in [0, 1] → `round(c·255)` (clamped); non-finite → 0.
#[inline]
pub fn quantize_confidence(c: f32) -> u8 {
    if c.is_finite() {
        (c.clamp(0.0, 1.0) as f64 * 255.0).round() as u8
    } else {
        0
    }
}

pub fn pseudo_schema(with_confidence: bool, metadata: HashMap<String, String>) -> Schema {
    let mut fields = vec![
        Field::new("key", DataType::Utf8, false),
        Field::new("height", DataType::Int32, false),
        Field::new("width", DataType::Int32, false),
        Field::new("depth", DataType::Binary, false),
    ];
    if with_confidence {
        fields.push(Field::new("confidence", DataType::Binary, false));
    }
    Schema::new_with_metadata(fields, metadata)
}

/// Writes one pseudo-label shard. The file (under a temporary name) is created by the first
/// `write`, whose confidence argument fixes the schema; nothing appears under `path` until
/// `finish` succeeds, and dropping an unfinished writer removes the temporary file.
pub struct PseudoWriter {
    path: PathBuf,
    height: usize,
    width: usize,
    compression: Compression,
    metadata: HashMap<String, String>,
    writer: Option<ShardWriter>,
    with_confidence: Option<bool>,
    schema: Option<SchemaRef>,
}

impl PseudoWriter {
    pub fn create(
        path: &Path,
        height: usize,
        width: usize,
        compression: Compression,
        metadata: HashMap<String, String>,
    ) -> Result<Self> {
        if height == 0 || width == 0 || height > i32::MAX as usize || width > i32::MAX as usize {
            return Err(CoreError::Invalid(format!(
                "pseudo-label size {height}x{width} must be positive"
            )));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
            && !dir.is_dir()
        {
            return Err(CoreError::NotFound {
                path: dir.to_path_buf(),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            height,
            width,
            compression,
            metadata,
            writer: None,
            with_confidence: None,
            schema: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn rows(&self) -> usize {
        self.writer.as_ref().map_or(0, |w| w.rows())
    }

    fn ensure_writer(&mut self, with_confidence: bool) -> Result<()> {
        match self.with_confidence {
            Some(c) if c != with_confidence => Err(CoreError::Invalid(format!(
                "{}: confidence was {} in earlier writes; every write must {}",
                self.path.display(),
                if c { "given" } else { "absent" },
                if c {
                    "pass a confidence map"
                } else {
                    "omit the confidence map"
                }
            ))),
            Some(_) => Ok(()),
            None => {
                let mut md = self.metadata.clone();
                md.insert(DEPTH_ENCODING_KEY.into(), VDELTA_BYTEPLANES.into());
                let schema = pseudo_schema(with_confidence, md);
                let w = ShardWriter::create(&self.path, schema, self.compression)?;
                self.schema = Some(w.schema().clone());
                self.writer = Some(w);
                self.with_confidence = Some(with_confidence);
                Ok(())
            }
        }
    }

    /// Append `keys.len()` rows: `depth` is N·H·W quantised values, `confidence` N·H·W bytes.
    pub fn write_quantized(
        &mut self,
        keys: &[String],
        depth: &[u16],
        confidence: Option<&[u8]>,
    ) -> Result<()> {
        let plane = self.height * self.width;
        let n = keys.len();
        if depth.len() != n * plane {
            return Err(CoreError::Invalid(format!(
                "depth has {} values for {n} keys of {}x{}",
                depth.len(),
                self.height,
                self.width
            )));
        }
        if let Some(c) = confidence
            && c.len() != n * plane
        {
            return Err(CoreError::Invalid(format!(
                "confidence has {} values for {n} keys",
                c.len()
            )));
        }
        self.ensure_writer(confidence.is_some())?;
        if n == 0 {
            return Ok(());
        }
        // Encode straight into one values buffer and hand it to Arrow without another copy.
        let mut bytes = vec![0u8; 2 * n * plane];
        for (q, dst) in depth.chunks_exact(plane).zip(bytes.chunks_exact_mut(2 * plane)) {
            encode_vdelta_planes(q, self.width, dst);
        }
        let fixed = |v: Vec<u8>, cell: usize| -> ArrayRef {
            let offsets = OffsetBuffer::from_lengths(std::iter::repeat_n(cell, n));
            Arc::new(BinaryArray::new(offsets, Buffer::from_vec(v), None))
        };
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(keys.iter())),
            Arc::new(Int32Array::from_value(self.height as i32, n)),
            Arc::new(Int32Array::from_value(self.width as i32, n)),
            fixed(bytes, 2 * plane),
        ];
        if let Some(c) = confidence {
            cols.push(fixed(c.to_vec(), plane));
        }
        let schema = self.schema.clone().expect("writer created");
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| CoreError::shard(&self.path, format!("building batch: {e}")))?;
        self.writer.as_mut().expect("writer created").write(&batch)
    }

    /// Quantise metres (and confidences in [0, 1]) and append.
    pub fn write(&mut self, keys: &[String], depth: &[f32], confidence: Option<&[f32]>) -> Result<()> {
        let q: Vec<u16> = depth.iter().map(|&d| quantize_depth(d)).collect();
        let c: Option<Vec<u8>> = confidence.map(|c| c.iter().map(|&v| quantize_confidence(v)).collect());
        self.write_quantized(keys, &q, c.as_deref())
    }

    /// Footer, fsync, rename. A writer that never wrote produces an empty shard (no confidence).
    pub fn finish(mut self) -> Result<usize> {
        if self.writer.is_none() {
            self.ensure_writer(false)?;
        }
        self.writer.take().expect("writer created").finish()
    }

    /// Drop the temporary file; nothing is left under the final name.
    pub fn abort(mut self) {
        self.writer.take();
    }
}

/// One row of a pseudo-label shard.
#[derive(Debug, Clone, PartialEq)]
pub struct PseudoRow {
    pub key: String,
    pub height: usize,
    pub width: usize,
    pub depth: Vec<u16>,
    pub confidence: Option<Vec<u8>>,
}

/// Read every row (tests and tools; training reads through the loader).
pub fn read_pseudo(path: &Path) -> Result<Vec<PseudoRow>> {
    let f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    let r = FileReader::try_new(f, None).map_err(|e| {
        CoreError::shard(
            path,
            format!("not a readable Arrow IPC file (truncated or corrupt?): {e}"),
        )
    })?;
    let encoded = depth_is_encoded(r.schema().metadata().get(DEPTH_ENCODING_KEY).map(String::as_str))
        .map_err(|e| CoreError::shard(path, e))?;
    let mut out = Vec::new();
    for b in r {
        let b = b.map_err(|e| CoreError::shard(path, format!("corrupt record batch: {e}")))?;
        let col = |n: &str| {
            b.column_by_name(n)
                .ok_or_else(|| CoreError::shard(path, format!("column {n} missing")))
        };
        let bad = |n: &str| CoreError::shard(path, format!("column {n} has the wrong type"));
        let key = col("key")?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| bad("key"))?;
        let h = col("height")?
            .as_any()
            .downcast_ref::<Int32Array>()
            .ok_or_else(|| bad("height"))?;
        let w = col("width")?
            .as_any()
            .downcast_ref::<Int32Array>()
            .ok_or_else(|| bad("width"))?;
        let d = col("depth")?
            .as_any()
            .downcast_ref::<BinaryArray>()
            .ok_or_else(|| bad("depth"))?;
        let conf = match b.column_by_name("confidence") {
            Some(c) => Some(
                c.as_any()
                    .downcast_ref::<BinaryArray>()
                    .ok_or_else(|| bad("confidence"))?,
            ),
            None => None,
        };
        for i in 0..b.num_rows() {
            let (hh, ww) = (h.value(i).max(0) as usize, w.value(i).max(0) as usize);
            let raw = d.value(i);
            if raw.len() != hh * ww * 2 {
                return Err(CoreError::shard(
                    path,
                    format!("row {i}: depth has {} bytes for {hh}x{ww}", raw.len()),
                ));
            }
            let mut depth = Vec::new();
            if encoded {
                decode_vdelta_planes(raw, hh, ww, &mut depth)
                    .map_err(|e| CoreError::shard(path, format!("row {i}: {e}")))?;
            } else {
                depth = raw
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]))
                    .collect();
            }
            out.push(PseudoRow {
                key: key.value(i).to_string(),
                height: hh,
                width: ww,
                depth,
                confidence: conf.filter(|c| !c.is_null(i)).map(|c| c.value(i).to_vec()),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_metadata_key(p: &Path) -> Option<String> {
        crate::shard::read_metadata(p)
            .unwrap()
            .get(DEPTH_ENCODING_KEY)
            .cloned()
    }

    #[test]
    fn quantisation() {
        assert_eq!(quantize_depth(0.0), 0);
        assert_eq!(quantize_depth(-1.0), 0);
        assert_eq!(quantize_depth(f32::NAN), 0);
        assert_eq!(quantize_depth(f32::INFINITY), 0);
        assert_eq!(quantize_depth(1e-6), 1);
        assert_eq!(quantize_depth(1.0), 256);
        assert_eq!(quantize_depth(1000.0), 65535);
        for d in [0.01f32, 3.3, 12.345, 79.99] {
            assert!((quantize_depth(d) as f32 / 256.0 - d).abs() <= 1.0 / 512.0 + 1e-6);
        }
        assert_eq!(quantize_confidence(0.5), 128);
        assert_eq!(quantize_confidence(2.0), 255);
    }

    #[test]
    fn quantisation_matches_f64_rounding() {
        // The reference: floor(d·256 + 0.5) in f64, clamped (numpy's form in pseudo_io.py).
        use rand_core::Rng;
        let mut st = crate::augment::sample_rng(3, 0, 0);
        for i in 0..300_000u32 {
            let d = match i % 3 {
                0 => crate::augment::unit(&mut st) as f32 * 300.0,
                1 => (i / 3) as f32 / 512.0, // every half-unit tie up to ~195 m
                _ => f32::from_bits(st.next_u32()),
            };
            let want = if d.is_finite() && d > 0.0 {
                ((d as f64 * 256.0 + 0.5).floor()).clamp(1.0, 65535.0) as u16
            } else {
                0
            };
            assert_eq!(quantize_depth(d), want, "{d}");
        }
    }

    #[test]
    fn vdelta_planes_roundtrip() {
        for (h, w) in [(1, 1), (1, 7), (5, 1), (4, 6), (256, 512)] {
            let q: Vec<u16> = (0..h * w)
                .map(|i| ((i * 7919) % 65536) as u16 ^ (i as u16).rotate_left(5))
                .collect();
            let mut enc = vec![0u8; 2 * h * w];
            encode_vdelta_planes(&q, w, &mut enc);
            assert_eq!(enc.len(), 2 * h * w);
            let mut back = vec![9; 3];
            decode_vdelta_planes(&enc, h, w, &mut back).unwrap();
            assert_eq!(back, q);
            assert!(decode_vdelta_planes(&enc[1..], h, w, &mut back).is_err());
        }
        // Row 1 minus row 0, low bytes first: the layout the docs decode with numpy.
        let mut enc = vec![0u8; 8];
        encode_vdelta_planes(&[1, 258, 3, 0], 2, &mut enc);
        assert_eq!(enc, vec![1, 2, 2, 254, 0, 1, 0, 254]);
    }

    #[test]
    fn roundtrip_abort_and_schema_consistency() {
        let dir = tempfile::tempdir().unwrap();
        for (i, c) in [Compression::None, Compression::Lz4, Compression::Zstd]
            .into_iter()
            .enumerate()
        {
            let p = dir.path().join(format!("p{i}.arrow"));
            let md = HashMap::from([("mde".to_string(), "{\"generation\":1}".to_string())]);
            let mut w = PseudoWriter::create(&p, 2, 3, c, md).unwrap();
            let keys = vec!["a".to_string(), "b".to_string()];
            let depth: Vec<f32> = (0..12).map(|v| v as f32 * 0.7).collect();
            let conf: Vec<f32> = (0..12).map(|v| v as f32 / 11.0).collect();
            w.write(&keys, &depth, Some(&conf)).unwrap();
            assert!(
                w.write(&keys, &depth, None).is_err(),
                "schema is fixed by the first write"
            );
            assert!(!p.exists());
            assert_eq!(w.finish().unwrap(), 2);
            let rows = read_pseudo(&p).unwrap();
            assert_eq!(rows.len(), 2);
            assert_eq!(rows[1].key, "b");
            assert_eq!(rows[1].depth[0], quantize_depth(6.0 * 0.7));
            assert_eq!(
                rows[0].depth,
                depth[..6].iter().map(|&d| quantize_depth(d)).collect::<Vec<_>>()
            );
            assert_eq!(read_metadata_key(&p), Some(VDELTA_BYTEPLANES.to_string()));
            assert_eq!(rows[1].confidence.as_ref().unwrap()[5], 255);
        }
        let p = dir.path().join("aborted.arrow");
        let mut w = PseudoWriter::create(&p, 2, 2, Compression::Zstd, HashMap::new()).unwrap();
        w.write(&["k".to_string()], &[1.0; 4], None).unwrap();
        w.abort();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }
}
