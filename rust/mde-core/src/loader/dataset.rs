//! Datasets: sources, their shards (from the split's manifest), the row index and the key join
//! with pseudo-label generations.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use super::ipc_rows::{COL_NAMES, Col, ShardFile, VarCol, parse_shard, read_i32_col, sherr};
use crate::error::{CoreError, Result};
use crate::shard::Manifest;
use crate::shard::naming::MANIFEST;

/// One source of rows: a split directory (manifest.json + shards), optionally taking its depth
/// from a pseudo-label generation (`depth_from`, joined by key).
#[derive(Debug, Clone)]
pub struct SourceSpec {
    pub path: PathBuf,
    pub depth_from: Option<PathBuf>,
    /// Relative sampling rate of this source's rows (1 = as often as any other row).
    pub weight: f64,
}

/// A shard file with the row count and byte size its manifest entry promises.
type ShardEntry = (PathBuf, Option<u64>, Option<u64>);

/// Shards of a split, in manifest order; without a manifest, the directory's `.arrow` files
/// in name order; a file path is a split of one shard.
fn split_files(dir: &Path) -> Result<Vec<ShardEntry>> {
    if dir.is_file() {
        return Ok(vec![(dir.to_path_buf(), None, None)]);
    }
    if !dir.is_dir() {
        return Err(CoreError::NotFound {
            path: dir.to_path_buf(),
        });
    }
    let man = dir.join(MANIFEST);
    if man.is_file() {
        let m = Manifest::read(dir)?;
        return Ok(m
            .shards
            .into_iter()
            .map(|e| (dir.join(e.file), e.rows, e.bytes))
            .collect());
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| CoreError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "arrow") && !p.to_string_lossy().contains(".tmp"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(CoreError::NotFound { path: man });
    }
    Ok(files.into_iter().map(|p| (p, None, None)).collect())
}

/// Keys (one arena) and stored sizes of a run of rows.
#[derive(Default)]
struct RowMeta {
    arena: String,
    ends: Vec<u64>,
    sizes: Vec<[u32; 2]>,
}

impl RowMeta {
    fn key(&self, i: usize) -> &str {
        let a = if i == 0 { 0 } else { self.ends[i - 1] as usize };
        &self.arena[a..self.ends[i] as usize]
    }
    fn len(&self) -> usize {
        self.ends.len()
    }
}

/// Open and index a split's shards; read keys and sizes. Returns file indices into `files`.
fn index_split(
    dir: &Path,
    need: &[Col],
    files: &mut Vec<ShardFile>,
    meta: &mut RowMeta,
) -> Result<(Vec<usize>, Vec<u64>)> {
    let mut ids = Vec::new();
    let mut starts = vec![0u64];
    for (path, rows, bytes) in split_files(dir)? {
        if let Some(b) = bytes {
            let actual = std::fs::metadata(&path)
                .map_err(|e| CoreError::io(&path, e))?
                .len();
            if actual != b {
                return Err(sherr(
                    &path,
                    format!("{actual} bytes but the manifest says {b} (truncated or replaced?)"),
                ));
            }
        }
        let sf = parse_shard(&path)?;
        for c in need {
            if !sf.has[*c as usize] {
                return Err(sherr(&path, format!("column {} missing", COL_NAMES[*c as usize])));
            }
        }
        if let Some(r) = rows
            && r != sf.rows()
        {
            return Err(sherr(
                &path,
                format!("{} rows but the manifest says {r}", sf.rows()),
            ));
        }
        let f = File::open(&path).map_err(|e| CoreError::io(&path, e))?;
        for b in &sf.batches {
            let key = VarCol::read(&f, &path, b.col(&path, Col::Key)?, b.codec)?;
            let h = read_i32_col(&f, &path, b.col(&path, Col::Height)?, b.codec)?;
            let w = read_i32_col(&f, &path, b.col(&path, Col::Width)?, b.codec)?;
            // Both columns hold exactly `b.rows` values (their node lengths equal the batch's).
            for (r, (&h, &w)) in h.iter().zip(&w).enumerate() {
                let k = key.get(&path, r)?.ok_or_else(|| sherr(&path, "null key"))?;
                let k = std::str::from_utf8(k).map_err(|_| sherr(&path, "key is not UTF-8 (corrupt)"))?;
                if h <= 0 || w <= 0 {
                    return Err(sherr(&path, format!("row {k:?} has size {h}x{w}")));
                }
                meta.arena.push_str(k);
                meta.ends.push(meta.arena.len() as u64);
                meta.sizes.push([h as u32, w as u32]);
            }
        }
        starts.push(starts.last().unwrap() + sf.rows());
        ids.push(files.len());
        files.push(sf);
    }
    Ok((ids, starts))
}

/// A source's depth taken from a pseudo-label generation.
pub(super) struct Join {
    pub path: PathBuf,
    pub files: Vec<usize>,
    pub starts: Vec<u64>,
    pub sizes: Vec<[u32; 2]>,
    /// For each row of the source, its row in the pseudo-label generation.
    pub rows_for: Vec<u64>,
}

pub(super) struct SourceIndex {
    pub path: PathBuf,
    pub files: Vec<usize>,
    pub starts: Vec<u64>,
    /// First global row id of this source.
    pub first: u64,
    pub rows: u64,
    pub weight: f64,
    pub depth_from: Option<Join>,
}

/// Where a global row lives.
pub(super) struct Loc {
    pub source: usize,
    pub local: u64,
    pub file: usize,
    pub batch: usize,
    pub row: usize,
}

/// (file, batch, row in batch) of row `local` of a split made of `files[ids]`.
pub(super) fn locate_in(
    files: &[ShardFile],
    ids: &[usize],
    starts: &[u64],
    local: u64,
) -> (usize, usize, usize) {
    let s = starts.partition_point(|&x| x <= local) - 1;
    let fid = ids[s];
    let (b, r) = files[fid].locate(local - starts[s]);
    (fid, b, r)
}

/// The immutable index of all sources. Shared by every thread; holds no locks.
pub struct Dataset {
    pub(super) files: Vec<ShardFile>,
    pub(super) sources: Vec<SourceIndex>,
    meta: RowMeta,
}

impl Dataset {
    pub fn open(specs: &[SourceSpec]) -> Result<Self> {
        if specs.is_empty() {
            return Err(CoreError::Invalid("the loader needs at least one source".into()));
        }
        let mut files = Vec::new();
        let mut meta = RowMeta::default();
        let mut sources = Vec::new();
        for s in specs {
            if !(s.weight.is_finite() && s.weight >= 0.0) {
                return Err(CoreError::Invalid(format!(
                    "{}: weight {} must be finite and >= 0",
                    s.path.display(),
                    s.weight
                )));
            }
            let first = meta.len() as u64;
            let (ids, starts) = index_split(
                &s.path,
                &[Col::Key, Col::Height, Col::Width, Col::Image],
                &mut files,
                &mut meta,
            )?;
            let rows = *starts.last().unwrap();
            let depth_from = match &s.depth_from {
                None => None,
                Some(dp) => Some(join(dp, s, &meta, first, rows, &mut files)?),
            };
            sources.push(SourceIndex {
                path: s.path.clone(),
                files: ids,
                starts,
                first,
                rows,
                weight: s.weight,
                depth_from,
            });
        }
        Ok(Self { files, sources, meta })
    }

    pub fn num_rows(&self) -> u64 {
        self.meta.len() as u64
    }
    pub fn num_sources(&self) -> usize {
        self.sources.len()
    }
    pub fn source_rows(&self, s: usize) -> u64 {
        self.sources[s].rows
    }
    pub fn source_path(&self, s: usize) -> &Path {
        &self.sources[s].path
    }
    pub fn source_depth_from(&self, s: usize) -> Option<&Path> {
        self.sources[s].depth_from.as_ref().map(|j| j.path.as_path())
    }
    pub fn key(&self, row: u64) -> &str {
        self.meta.key(row as usize)
    }
    /// Stored (height, width) of a row.
    pub fn size(&self, row: u64) -> (usize, usize) {
        let [h, w] = self.meta.sizes[row as usize];
        (h as usize, w as usize)
    }
    pub fn source_of(&self, row: u64) -> usize {
        self.sources.partition_point(|s| s.first <= row) - 1
    }
    pub(super) fn locate(&self, row: u64) -> Loc {
        let source = self.source_of(row);
        let s = &self.sources[source];
        let local = row - s.first;
        let (file, batch, r) = locate_in(&self.files, &s.files, &s.starts, local);
        Loc {
            source,
            local,
            file,
            batch,
            row: r,
        }
    }
}

/// Index the pseudo-label generation `dp` and find, by key, the row of each of the source's
/// rows (`first..first + rows` of `meta`); every key must have one.
fn join(
    dp: &Path,
    s: &SourceSpec,
    meta: &RowMeta,
    first: u64,
    rows: u64,
    files: &mut Vec<ShardFile>,
) -> Result<Join> {
    let mut pm = RowMeta::default();
    let (pids, pstarts) = index_split(
        dp,
        &[Col::Key, Col::Height, Col::Width, Col::Depth],
        files,
        &mut pm,
    )?;
    let mut by_key: HashMap<&str, u64> = HashMap::with_capacity(pm.len());
    for i in 0..pm.len() {
        by_key.insert(pm.key(i), i as u64);
    }
    let mut rows_for = Vec::with_capacity(rows as usize);
    let mut missing = Vec::new();
    for i in first..first + rows {
        match by_key.get(meta.key(i as usize)) {
            Some(&r) => rows_for.push(r),
            None => {
                missing.push(meta.key(i as usize).to_string());
                rows_for.push(0);
            }
        }
    }
    if !missing.is_empty() {
        return Err(CoreError::shard(
            dp,
            format!(
                "{} of the {rows} keys of {} have no pseudo-label here, e.g. {:?}",
                missing.len(),
                s.path.display(),
                &missing[..missing.len().min(3)]
            ),
        ));
    }
    drop(by_key);
    Ok(Join {
        path: dp.to_path_buf(),
        files: pids,
        starts: pstarts,
        sizes: pm.sizes,
        rows_for,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loader::Loader;
    use crate::loader::test_support::{opts, source, write_split};
    use crate::shard::Compression;

    #[test]
    fn truncated_shard_is_named() {
        let dir = tempfile::tempdir().unwrap();
        write_split(dir.path(), 10, 5, 5, Compression::Zstd, true);
        let p = dir.path().join("part-00001.arrow");
        let b = std::fs::read(&p).unwrap();
        std::fs::write(&p, &b[..b.len() / 2]).unwrap();
        let e = Loader::new(&[source(dir.path())], opts())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("part-00001.arrow"), "{e}");
    }

    #[test]
    fn manifest_gates_the_split() {
        let dir = tempfile::tempdir().unwrap();
        write_split(dir.path(), 6, 3, 3, Compression::None, false);
        let man = dir.path().join("manifest.json");
        let good = std::fs::read_to_string(&man).unwrap();
        let open = || Dataset::open(&[source(dir.path())]).map(|d| d.num_rows());
        assert_eq!(open().unwrap(), 6);
        // Unknown fields are ignored; an explicit `complete: true` is fine.
        let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
        v["complete"] = true.into();
        v["fingerprint"] = "abc".into();
        std::fs::write(&man, v.to_string()).unwrap();
        assert_eq!(open().unwrap(), 6);
        type Edit = fn(&mut serde_json::Value);
        let cases: [(Edit, &str); 4] = [
            (|v| v["complete"] = false.into(), "incomplete"),
            (|v| v["shards"][0]["rows"] = 4.into(), "the manifest says 4"),
            (|v| v["shards"][1]["bytes"] = 1.into(), "the manifest says 1"),
            (
                |v| {
                    v["shards"][0].as_object_mut().unwrap().remove("file");
                },
                "shard entry 0 has no \"file\"",
            ),
        ];
        for (edit, want) in cases {
            let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
            edit(&mut v);
            std::fs::write(&man, v.to_string()).unwrap();
            let e = open().unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
        std::fs::write(&man, "{\"complete\": true}").unwrap();
        let e = open().unwrap_err().to_string();
        assert!(e.contains("no \"shards\" list"), "{e}");
        std::fs::write(&man, "{not json").unwrap();
        let e = open().unwrap_err().to_string();
        assert!(
            e.contains("corrupt manifest") && e.contains("manifest.json"),
            "{e}"
        );
    }
}
