//! One sample's stored image and depth, read through the per-process caches into per-thread
//! scratch buffers: the row of the source, the depth of its pseudo-label row when the source
//! takes depth from a generation (resized to the image when the sizes differ).

use std::sync::Arc;

use super::cache::Runtime;
use super::dataset::{Dataset, locate_in};
use super::ipc_rows::{CellBuf, Codec, Col, VarCol, read_one_row_zstd, read_var_row, sherr};
use crate::augment::pack_depth_confidence;
use crate::error::Result;
use crate::resize::{SparseResize, resize_sparse};
use crate::shard::codec::{DepthEncoding, unzstd};

/// Per-thread buffers reused from sample to sample (no large allocation, no page faults).
#[derive(Default)]
pub(super) struct Scratch {
    pub image: Vec<u8>,
    pub depth: Vec<u16>,
    /// An encoded pseudo-label cell before decoding.
    encoded: Vec<u8>,
    /// Its byte planes, when the cell is a zstd frame.
    planes: Vec<u8>,
    pub geo: Vec<u8>,
    pub dgeo: Vec<u16>,
    /// A pseudo-label's confidence map (H·W bytes) before packing.
    conf: Vec<u8>,
    /// Depth and confidence packed per pixel, `depth << 8 | confidence` (0 where depth is
    /// invalid), so every geometric step picks the same source pixel for both: the sparse
    /// resize and the rotation choose by position and validity only, never by value.
    pub packed: Vec<u32>,
    pub pgeo: Vec<u32>,
}

/// What [`Dataset::read_row`] put in the scratch buffers besides the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum RowDepth {
    /// No depth (an unlabeled row without a generation): all invalid.
    None,
    /// GT or pseudo-label depth in `Scratch::depth`.
    Depth,
    /// A pseudo-label with its confidence, in `Scratch::packed`.
    Packed,
}

thread_local! {
    /// The compressed bytes of a one-row column being decoded (see [`read_one_row_zstd`]).
    static RAW: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
    pub(super) static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

impl Dataset {
    /// Bytes of a variable-width cell into `buf` (false = null); the file is held to its
    /// manifest's sha256 first (once).
    fn read_var(
        &self,
        rt: &Runtime,
        file: usize,
        batch: usize,
        row: usize,
        col: Col,
        buf: &mut impl CellBuf,
    ) -> Result<bool> {
        self.ensure_checked(file)?;
        let sf = &self.files[file];
        let b = &sf.batches[batch];
        let c = b.col(&sf.path, col)?;
        let f = rt.files.get(file, &sf.path)?;
        match b.codec {
            None => read_var_row(&f, &sf.path, c, row, buf),
            Some(codec) => {
                let key = (file, batch, col as usize);
                let vc = match rt.cols.get(&key) {
                    Some(v) => v,
                    // A one-row column is only read again in a later epoch. Once the cache has
                    // had to evict, the data does not fit it, and an LRU cache of a shuffled
                    // order would hit only cache/data of those reads while paying for every
                    // insertion: decode straight into the sample's buffer instead, keeping what
                    // the cache holds.
                    None if codec == Codec::Zstd && c.len == 1 && rt.cols.full() => {
                        return RAW
                            .with(|raw| read_one_row_zstd(&f, &sf.path, c, &mut raw.borrow_mut(), buf));
                    }
                    None => {
                        let v = Arc::new(VarCol::read(&f, &sf.path, c, b.codec)?);
                        rt.cols.insert(key, v.clone());
                        v
                    }
                };
                match vc.get(&sf.path, row)? {
                    None => Ok(false),
                    Some(v) => {
                        buf.bytes_mut(v.len(), &sf.path)?.copy_from_slice(v);
                        buf.finish();
                        Ok(true)
                    }
                }
            }
        }
    }

    /// The depth cell at (file, batch, row) as H·W KITTI units into `s.depth`, decoding it when
    /// the file stores an encoded layout. Returns false for a null.
    fn read_depth(
        &self,
        rt: &Runtime,
        (file, batch, row): (usize, usize, usize),
        (h, w): (usize, usize),
        s: &mut Scratch,
        key: &str,
    ) -> Result<bool> {
        let enc = self.files[file].depth_encoding;
        if enc == DepthEncoding::Raw {
            return self.read_var(rt, file, batch, row, Col::Depth, &mut s.depth);
        }
        if !self.read_var(rt, file, batch, row, Col::Depth, &mut s.encoded)? {
            return Ok(false);
        }
        enc.decode(&s.encoded, h, w, &mut s.depth, &mut s.planes)
            .map_err(|e| sherr(&self.files[file].path, format!("{key}: {e}")))?;
        Ok(true)
    }

    /// The confidence cell at (file, batch, row), `len` bytes, into `s.conf`.
    fn read_confidence(
        &self,
        rt: &Runtime,
        (file, batch, row): (usize, usize, usize),
        len: usize,
        s: &mut Scratch,
        key: &str,
    ) -> Result<()> {
        let path = &self.files[file].path;
        let cell = if self.files[file].confidence_zstd {
            &mut s.encoded
        } else {
            &mut s.conf
        };
        if !self.read_var(rt, file, batch, row, Col::Confidence, cell)? {
            return Err(sherr(path, format!("{key}: confidence is null")));
        }
        if self.files[file].confidence_zstd {
            unzstd(&s.encoded, len, &mut s.conf)
                .map_err(|e| sherr(path, format!("{key}: confidence: {e}")))?;
        }
        if s.conf.len() != len {
            return Err(sherr(
                path,
                format!("{key}: confidence has {} values, expected {len}", s.conf.len()),
            ));
        }
        Ok(())
    }

    /// The stored image (H·W·3) and depth (H·W KITTI units) of a global row, into the scratch
    /// buffers; with `confidence`, a pseudo-label row's depth and confidence go packed into
    /// `Scratch::packed` instead.
    pub(super) fn read_row(
        &self,
        rt: &Runtime,
        row: u64,
        s: &mut Scratch,
        confidence: bool,
    ) -> Result<RowDepth> {
        let loc = self.locate(row);
        let (h, w) = self.size(row);
        let sf = &self.files[loc.file];
        let key = || self.key(row);
        let cell = if sf.image_zstd {
            &mut s.encoded
        } else {
            &mut s.image
        };
        if !self.read_var(rt, loc.file, loc.batch, loc.row, Col::Image, cell)? {
            return Err(sherr(&sf.path, format!("{}: image is null", key())));
        }
        if sf.image_zstd {
            unzstd(&s.encoded, h * w * 3, &mut s.image)
                .map_err(|e| sherr(&sf.path, format!("{}: image: {e}", key())))?;
        }
        if s.image.len() != h * w * 3 {
            return Err(sherr(
                &sf.path,
                format!("{}: image has {} bytes, expected {h}x{w}x3", key(), s.image.len()),
            ));
        }
        let src = &self.sources[loc.source];
        match &src.depth_from {
            Some(j) => {
                let prow = j.rows_for[loc.local as usize];
                let (pf, pb, pr) = locate_in(&self.files, &j.files, &j.starts, prow);
                let [ph, pw] = j.sizes[prow as usize];
                let (ph, pw) = (ph as usize, pw as usize);
                let ppath = &self.files[pf].path;
                let present = self.read_depth(rt, (pf, pb, pr), (ph, pw), s, key())?;
                if !present {
                    return Err(sherr(ppath, format!("{}: pseudo-label depth is null", key())));
                }
                if s.depth.len() != ph * pw {
                    return Err(sherr(
                        ppath,
                        format!("{}: depth has {} values for {ph}x{pw}", key(), s.depth.len()),
                    ));
                }
                if confidence {
                    self.read_confidence(rt, (pf, pb, pr), ph * pw, s, key())?;
                    s.packed.clear();
                    s.packed.extend(
                        s.depth
                            .iter()
                            .zip(&s.conf)
                            .map(|(&d, &c)| pack_depth_confidence(d, c)),
                    );
                    if (ph, pw) != (h, w) {
                        s.packed = resize_sparse(&s.packed, pw, ph, w, h, SparseResize::Nearest)?;
                    }
                    return Ok(RowDepth::Packed);
                }
                if (ph, pw) != (h, w) {
                    s.depth = resize_sparse(&s.depth, pw, ph, w, h, SparseResize::Nearest)?;
                }
                Ok(RowDepth::Depth)
            }
            None if sf.has[Col::Depth as usize] => {
                if !self.read_depth(rt, (loc.file, loc.batch, loc.row), (h, w), s, key())? {
                    return Ok(RowDepth::None);
                }
                if s.depth.len() != h * w {
                    return Err(sherr(
                        &sf.path,
                        format!("{}: depth has {} values, expected {h}x{w}", key(), s.depth.len()),
                    ));
                }
                Ok(RowDepth::Depth)
            }
            None => Ok(RowDepth::None),
        }
    }
}
