//! [`BackgroundPseudoWriter`]: the pseudo-label writer labelling uses, on the crate's generic
//! background writer.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::PseudoWriter;
use crate::error::{CoreError, Result};
use crate::shard::Compression;
use crate::shard::background::{BackgroundWriter, Sink};
use crate::shard::codec::{DepthEncoding, Maps, encode_cells, encode_confidence_cells, quantize_confidence};

/// Rows whose cells are encoded: what [`BackgroundPseudoWriter`] hands its writer thread.
pub struct Cells {
    pub keys: Vec<String>,
    pub depth: Vec<Vec<u8>>,
    pub confidence: Option<Vec<Vec<u8>>>,
}

impl Sink for PseudoWriter {
    type Chunk = Cells;
    fn rows(chunk: &Cells) -> usize {
        chunk.keys.len()
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn append(&mut self, c: Cells) -> Result<()> {
        self.write_cells(&c.keys, &c.depth, c.confidence.as_deref())
    }
    fn finish(self) -> Result<usize> {
        PseudoWriter::finish(self)
    }
}

/// Confidence maps handed to [`BackgroundPseudoWriter::write`]: in [0, 1], or already
/// quantised to bytes (0–255).
#[derive(Clone, Copy)]
pub enum Confidence<'a> {
    Unit(&'a [f32]),
    Bytes(&'a [u8]),
}

/// Chunks waiting for the pseudo-label writer thread: a few model batches.
const PSEUDO_WRITER_QUEUE: usize = 4;

/// A pseudo-label shard written in the background. `write` quantises, encodes and compresses
/// on the calling thread (map by map in parallel) and hands the cells to a writer thread that
/// appends them (one record batch per `write`); `finish` waits for it, writes the footer,
/// fsyncs and renames. An error of the writer thread surfaces on the next `write` or on
/// `finish`; dropping it unfinished leaves no file.
pub struct BackgroundPseudoWriter {
    path: PathBuf,
    height: usize,
    width: usize,
    encoding: DepthEncoding,
    confidence_zstd: bool,
    /// Fixed by the first write: whether rows carry a confidence map.
    with_confidence: Option<bool>,
    writer: Option<BackgroundWriter<PseudoWriter>>,
    rows: usize,
}

impl BackgroundPseudoWriter {
    pub fn create(
        path: &Path,
        height: usize,
        width: usize,
        compression: Compression,
        metadata: HashMap<String, String>,
    ) -> Result<Self> {
        let w = PseudoWriter::create(path, height, width, compression, metadata)?;
        let (encoding, confidence_zstd) = (w.encoding(), w.confidence_zstd());
        Ok(Self {
            path: path.to_path_buf(),
            height,
            width,
            encoding,
            confidence_zstd,
            with_confidence: None,
            writer: Some(BackgroundWriter::spawn(
                w,
                "mde-pseudo-writer",
                PSEUDO_WRITER_QUEUE,
            )?),
            rows: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Rows handed to `write` so far.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Append `keys.len()` rows of N·H·W depth values and, if the first write had them,
    /// N·H·W confidences.
    pub fn write(
        &mut self,
        keys: Vec<String>,
        depth: Maps<'_>,
        confidence: Option<Confidence<'_>>,
    ) -> Result<()> {
        match self.with_confidence {
            Some(c) if c != confidence.is_some() => {
                return Err(CoreError::Invalid(format!(
                    "{}: the first write {} a confidence map, so every write must {}",
                    self.path.display(),
                    if c { "had" } else { "had no" },
                    if c { "pass one" } else { "omit it" }
                )));
            }
            _ => self.with_confidence = Some(confidence.is_some()),
        }
        let Some(w) = self.writer.as_mut() else {
            return Err(CoreError::Invalid("writer already finished or aborted".into()));
        };
        let (n, plane) = (keys.len(), self.height * self.width);
        let whole = |len: usize, what: &str| {
            if len == n * plane {
                Ok(())
            } else {
                Err(CoreError::Invalid(format!(
                    "{what} has {len} values for {n} keys of {}x{}",
                    self.height, self.width
                )))
            }
        };
        whole(depth.len(), "depth")?;
        let depth = encode_cells(depth, self.width, plane, self.encoding)?;
        let confidence = match confidence {
            None => None,
            Some(c) => {
                let bytes = match c {
                    Confidence::Unit(v) => Cow::Owned(v.iter().map(|&x| quantize_confidence(x)).collect()),
                    Confidence::Bytes(b) => Cow::Borrowed(b),
                };
                whole(bytes.len(), "confidence")?;
                Some(encode_confidence_cells(&bytes, plane, self.confidence_zstd)?)
            }
        };
        w.write(Cells {
            keys,
            depth,
            confidence,
        })?;
        self.rows += n;
        Ok(())
    }

    /// Footer, fsync, rename; returns the number of rows.
    pub fn finish(&mut self) -> Result<usize> {
        self.writer
            .take()
            .ok_or_else(|| CoreError::Invalid("writer already finished or aborted".into()))?
            .finish()
    }

    /// Discard everything; no file is left behind. A no-op after finish/abort.
    pub fn abort(&mut self) {
        if let Some(w) = self.writer.take() {
            w.abort();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_file_as_the_direct_writer_and_no_file_when_aborted() {
        let dir = crate::scratch::ScratchDir::new();
        let (h, w) = (3, 4);
        let depth: Vec<f32> = (0..5 * h * w).map(|v| v as f32 * 0.37).collect();
        let conf: Vec<f32> = (0..5 * h * w).map(|v| (v % 7) as f32 / 6.0).collect();
        let keys: Vec<String> = (0..5).map(|i| format!("k{i}")).collect();
        for c in [Compression::None, Compression::Lz4, Compression::Zstd] {
            let md = HashMap::from([("mde".to_string(), "{}".to_string())]);
            let direct = dir.path().join(format!("direct-{c:?}.arrow"));
            let mut d = PseudoWriter::create(&direct, h, w, c, md.clone()).unwrap();
            let bg = dir.path().join(format!("bg-{c:?}.arrow"));
            let mut b = BackgroundPseudoWriter::create(&bg, h, w, c, md).unwrap();
            for r in [0..2, 2..5] {
                let v = r.start * h * w..r.end * h * w;
                d.write(&keys[r.clone()], &depth[v.clone()], Some(&conf[v.clone()]))
                    .unwrap();
                let q: Vec<u8> = conf[v.clone()].iter().map(|&x| quantize_confidence(x)).collect();
                let cv = if r.start == 0 {
                    Confidence::Unit(&conf[v.clone()])
                } else {
                    Confidence::Bytes(&q)
                };
                b.write(keys[r].to_vec(), Maps::Metres(&depth[v]), Some(cv))
                    .unwrap();
            }
            assert_eq!(b.rows(), 5);
            assert!(!bg.exists());
            let e = b
                .write(vec!["x".into()], Maps::Metres(&depth[..h * w]), None)
                .unwrap_err();
            assert!(e.to_string().contains("every write must pass one"), "{e}");
            let e = b.write(
                vec!["x".into()],
                Maps::Metres(&depth[..5]),
                Some(Confidence::Unit(&conf[..5])),
            );
            assert!(e.unwrap_err().to_string().contains("depth has 5 values"));
            assert_eq!((d.finish().unwrap(), b.finish().unwrap()), (5, 5));
            assert_eq!(std::fs::read(&bg).unwrap(), std::fs::read(&direct).unwrap());
            assert!(b.finish().unwrap_err().to_string().contains("already finished"));
        }
        let p = dir.path().join("aborted.arrow");
        let mut b = BackgroundPseudoWriter::create(&p, h, w, Compression::Zstd, HashMap::new()).unwrap();
        b.write(vec!["a".into()], Maps::Metres(&depth[..h * w]), None)
            .unwrap();
        b.abort();
        b.abort();
        let e = b
            .write(vec!["b".into()], Maps::Metres(&depth[..h * w]), None)
            .unwrap_err();
        assert!(e.to_string().contains("finished or aborted"));
        {
            let mut dropped = BackgroundPseudoWriter::create(
                &dir.path().join("dropped.arrow"),
                h,
                w,
                Compression::Zstd,
                HashMap::new(),
            )
            .unwrap();
            dropped
                .write(vec!["a".into()], Maps::Metres(&depth[..h * w]), None)
                .unwrap();
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 6);
    }
}
