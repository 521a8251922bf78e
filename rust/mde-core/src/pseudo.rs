//! Pseudo-label shards: one row per image, keyed like the source rows. The layout (columns,
//! metadata keys, cell codecs) belongs to [`crate::shard`]; this module writes and reads whole
//! shards of it. Files are written through [`ShardWriter`]: temporary name, footer, fsync,
//! rename. [`BackgroundPseudoWriter`] is what labelling uses: maps are encoded on the caller's
//! thread (in parallel) and appended on a writer thread, overlapping the model's next batch.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, Int32Array, RecordBatch, StringArray};
use arrow_schema::SchemaRef;

use crate::error::{CoreError, Result};
use crate::shard::codec::{
    DepthEncoding, Maps, ZSTD, confidence_is_zstd, encode_cells, encode_confidence_cells,
    quantize_confidence, unzstd,
};
use crate::shard::schema::{CONFIDENCE_ENCODING_KEY, DEPTH_ENCODING_KEY, pseudo_schema};
use crate::shard::{Compression, ShardWriter};

mod background;
pub use background::{BackgroundPseudoWriter, Cells, Confidence};

/// Writes one pseudo-label shard. The file (under a temporary name) is created by the first
/// `write`, whose confidence argument fixes the schema; nothing appears under `path` until
/// `finish` succeeds, and dropping an unfinished writer removes the temporary file.
///
/// `compression` zstd (the default everywhere) compresses every cell on its own
/// ([`DXDY_ZIGZAG_BYTEPLANES_ZSTD`], confidence cells too) and leaves the Arrow file itself
/// uncompressed; lz4 compresses the Arrow buffers of each batch; none stores plain cells.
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

    /// How this writer's `depth` cells are encoded (what [`encode_cells`] must produce).
    pub fn encoding(&self) -> DepthEncoding {
        DepthEncoding::written(self.compression)
    }

    /// Whether confidence cells are zstd frames.
    pub fn confidence_zstd(&self) -> bool {
        self.compression == Compression::Zstd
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
                md.insert(DEPTH_ENCODING_KEY.into(), self.encoding().name().into());
                if with_confidence && self.confidence_zstd() {
                    md.insert(CONFIDENCE_ENCODING_KEY.into(), ZSTD.into());
                }
                let schema = pseudo_schema(with_confidence, md);
                // zstd shards carry compressed cells in an uncompressed Arrow file.
                let arrow = match self.compression {
                    Compression::Zstd => Compression::None,
                    c => c,
                };
                let w = ShardWriter::create(&self.path, schema, arrow)?;
                self.schema = Some(w.schema().clone());
                self.writer = Some(w);
                self.with_confidence = Some(with_confidence);
                Ok(())
            }
        }
    }

    fn check_maps(&self, values: usize, keys: usize, what: &str) -> Result<()> {
        if values != keys * self.height * self.width {
            return Err(CoreError::Invalid(format!(
                "{what} has {values} values for {keys} keys of {}x{}",
                self.height, self.width
            )));
        }
        Ok(())
    }

    /// Append `keys.len()` rows: `depth` is N·H·W quantised values, `confidence` N·H·W bytes.
    pub fn write_quantized(
        &mut self,
        keys: &[String],
        depth: &[u16],
        confidence: Option<&[u8]>,
    ) -> Result<()> {
        self.write_maps(keys, Maps::Units(depth), confidence.map(Cow::Borrowed))
    }

    /// Quantise metres (and confidences in [0, 1]) and append.
    pub fn write(&mut self, keys: &[String], depth: &[f32], confidence: Option<&[f32]>) -> Result<()> {
        let c = confidence.map(|c| Cow::Owned(c.iter().map(|&v| quantize_confidence(v)).collect()));
        self.write_maps(keys, Maps::Metres(depth), c)
    }

    fn write_maps(
        &mut self,
        keys: &[String],
        depth: Maps<'_>,
        confidence: Option<Cow<'_, [u8]>>,
    ) -> Result<()> {
        let plane = self.height * self.width;
        self.check_maps(depth.len(), keys.len(), "depth")?;
        if let Some(c) = &confidence {
            self.check_maps(c.len(), keys.len(), "confidence")?;
        }
        let cells = encode_cells(depth, self.width, plane, self.encoding())?;
        let conf = match confidence {
            Some(c) => Some(encode_confidence_cells(&c, plane, self.confidence_zstd())?),
            None => None,
        };
        self.write_cells(keys, &cells, conf.as_deref())
    }

    /// Append rows whose cells are already encoded: `depth` from [`encode_cells`] with
    /// [`Self::encoding`], `confidence` from [`encode_confidence_cells`] with
    /// [`Self::confidence_zstd`] (e.g. encoded on other threads). One record batch per call.
    pub fn write_cells(
        &mut self,
        keys: &[String],
        depth: &[Vec<u8>],
        confidence: Option<&[Vec<u8>]>,
    ) -> Result<()> {
        let n = keys.len();
        let plane = self.height * self.width;
        let fixed = (self.encoding() != DepthEncoding::DxDyZigzagZstd).then_some(2 * plane);
        if depth.len() != n || fixed.is_some_and(|len| depth.iter().any(|c| c.len() != len)) {
            return Err(CoreError::Invalid(format!(
                "{} depth cells for {n} keys (expected {})",
                depth.len(),
                fixed.map_or("zstd frames".into(), |l| format!("{l} bytes each"))
            )));
        }
        if let Some(c) = confidence
            && (c.len() != n || (!self.confidence_zstd() && c.iter().any(|c| c.len() != plane)))
        {
            return Err(CoreError::Invalid(format!(
                "{} confidence cells for {n} keys",
                c.len()
            )));
        }
        self.ensure_writer(confidence.is_some())?;
        if n == 0 {
            return Ok(());
        }
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(keys.iter())),
            Arc::new(Int32Array::from_value(self.height as i32, n)),
            Arc::new(Int32Array::from_value(self.width as i32, n)),
            Arc::new(BinaryArray::from_iter_values(depth.iter())),
        ];
        if let Some(c) = confidence {
            cols.push(Arc::new(BinaryArray::from_iter_values(c.iter())));
        }
        let schema = self.schema.clone().expect("writer created");
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| CoreError::shard(&self.path, format!("building batch: {e}")))?;
        self.writer.as_mut().expect("writer created").write(&batch)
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

/// Read every row (tests and tools; training reads through the loader). A shard listed in the
/// manifest beside it is held to its entry first (size, sha256 once per process, rows).
pub fn read_pseudo(path: &Path) -> Result<Vec<PseudoRow>> {
    let expect = crate::shard::integrity::check_listed(path)?;
    let rows = read_pseudo_rows(path)?;
    if let Some(e) = expect {
        e.check_rows(path, rows.len() as u64)?;
    }
    Ok(rows)
}

fn read_pseudo_rows(path: &Path) -> Result<Vec<PseudoRow>> {
    let r = crate::shard::reader::open(path)?;
    let encoding =
        DepthEncoding::from_metadata(r.schema().metadata().get(DEPTH_ENCODING_KEY).map(String::as_str))
            .map_err(|e| CoreError::shard(path, e))?;
    let conf_zstd = confidence_is_zstd(
        r.schema()
            .metadata()
            .get(CONFIDENCE_ENCODING_KEY)
            .map(String::as_str),
    )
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
        // Rows decode independently (per-cell frames), so in parallel.
        let rows: Vec<PseudoRow> = crate::parallel::map(b.num_rows(), Vec::new, |scratch, i| {
            let (hh, ww) = (h.value(i).max(0) as usize, w.value(i).max(0) as usize);
            let mut depth = Vec::new();
            encoding
                .decode(d.value(i), hh, ww, &mut depth, scratch)
                .map_err(|e| CoreError::shard(path, format!("row {i}: {e}")))?;
            let confidence = match conf.filter(|c| !c.is_null(i)) {
                None => None,
                Some(c) if conf_zstd => {
                    let mut v = Vec::new();
                    unzstd(c.value(i), hh * ww, &mut v)
                        .map_err(|e| CoreError::shard(path, format!("row {i}: confidence: {e}")))?;
                    Some(v)
                }
                Some(c) if c.value(i).len() == hh * ww => Some(c.value(i).to_vec()),
                Some(c) => {
                    return Err(CoreError::shard(
                        path,
                        format!(
                            "row {i}: confidence has {} bytes, expected {}",
                            c.value(i).len(),
                            hh * ww
                        ),
                    ));
                }
            };
            Ok(PseudoRow {
                key: key.value(i).to_string(),
                height: hh,
                width: ww,
                depth,
                confidence,
            })
        })?;
        out.extend(rows);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shard::codec::quantize_depth;

    fn read_metadata_key(p: &Path) -> Option<String> {
        crate::shard::read_metadata(p)
            .unwrap()
            .get(DEPTH_ENCODING_KEY)
            .cloned()
    }

    #[test]
    fn roundtrip_abort_and_schema_consistency() {
        let dir = crate::scratch::ScratchDir::new();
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
            let want = DepthEncoding::written(c).name().to_string();
            assert_eq!(read_metadata_key(&p), Some(want));
            let conf_md = crate::shard::read_metadata(&p)
                .unwrap()
                .get(CONFIDENCE_ENCODING_KEY)
                .cloned();
            assert_eq!(conf_md, (c == Compression::Zstd).then(|| ZSTD.to_string()));
            assert_eq!(rows[1].confidence.as_ref().unwrap()[5], 255);
            assert_eq!(rows[0].confidence.as_ref().unwrap()[0], 0);
        }
        let p = dir.path().join("aborted.arrow");
        let mut w = PseudoWriter::create(&p, 2, 2, Compression::Zstd, HashMap::new()).unwrap();
        w.write(&["k".to_string()], &[1.0; 4], None).unwrap();
        w.abort();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }
}
