//! Datasets: sources, their shards (from the split's manifest), the row index and the key join
//! with pseudo-label generations.
//!
//! Every shard is held to its manifest entry ([`crate::shard::integrity`]): size and row count
//! when the index is built, sha256 lazily, on the worker thread that first reads one of its
//! rows (once per file and process), so no batch holds a row of a file that differs from its
//! manifest. An index that cannot be built is explained by a differing file when there is one.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use super::ipc_rows::{COL_NAMES, Col, ShardFile, VarCol, parse_shard, read_i32_col, sherr};
use crate::error::{CoreError, Result};
use crate::shard::Manifest;
use crate::shard::integrity::{self, Expected};
use crate::shard::manifest::resolve_entry;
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

/// A shard file with what its manifest entry promises.
type ShardEntry = (PathBuf, Expected);

/// Shards of a split, in manifest order; without a manifest, the directory's `.arrow` files
/// in name order; a file path is a split of one shard (held to the entry of the manifest
/// beside it, when one lists it).
fn split_files(dir: &Path) -> Result<Vec<ShardEntry>> {
    if dir.is_file() {
        let e = integrity::listed(dir)?.unwrap_or_default();
        return Ok(vec![(dir.to_path_buf(), e)]);
    }
    if !dir.is_dir() {
        return Err(CoreError::NotFound {
            path: dir.to_path_buf(),
        });
    }
    let man = dir.join(MANIFEST);
    if man.is_file() {
        let m = Manifest::read(dir)?;
        return m
            .shards
            .iter()
            .map(|e| Ok((resolve_entry(dir, &e.file)?, Expected::from(e))))
            .collect();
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
    Ok(files.into_iter().map(|p| (p, Expected::default())).collect())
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

/// The shard files of every source, with what their manifests promise (file ids are indices).
#[derive(Default)]
struct Files {
    shards: Vec<ShardFile>,
    expect: Vec<Expected>,
}

/// Open and index a split's shards; read keys and sizes. Returns file indices into `files`.
fn index_split(
    dir: &Path,
    need: &[Col],
    files: &mut Files,
    meta: &mut RowMeta,
) -> Result<(Vec<usize>, Vec<u64>)> {
    let mut ids = Vec::new();
    let mut starts = vec![0u64];
    for (path, expect) in split_files(dir)? {
        integrity::check_size(&path, &expect)?;
        let sf = parse_shard(&path)?;
        for c in need {
            if !sf.has[*c as usize] {
                return Err(sherr(&path, format!("column {} missing", COL_NAMES[*c as usize])));
            }
        }
        expect.check_rows(&path, sf.rows())?;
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
        ids.push(files.shards.len());
        files.shards.push(sf);
        files.expect.push(expect);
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
    /// What each file's manifest entry promises, and whether its sha256 was checked here.
    expect: Vec<Expected>,
    checked: Vec<AtomicBool>,
    /// Whether files are hashed before their rows are read (`MDE_VERIFY`, at open).
    sha256: bool,
}

impl Dataset {
    /// Index the sources. A failure caused by a file that differs from its manifest (a
    /// corrupt key, a row count) is reported as that difference ([`CoreError::Verify`]).
    pub fn open(specs: &[SourceSpec]) -> Result<Self> {
        Self::open_index(specs).map_err(|e| explain(specs, e))
    }

    fn open_index(specs: &[SourceSpec]) -> Result<Self> {
        if specs.is_empty() {
            return Err(CoreError::Invalid("the loader needs at least one source".into()));
        }
        let mut files = Files::default();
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
        let checked = files.expect.iter().map(|_| AtomicBool::new(false)).collect();
        Ok(Self {
            files: files.shards,
            sources,
            meta,
            expect: files.expect,
            checked,
            sha256: integrity::sha256_enabled(),
        })
    }

    /// Hold file `file` to its manifest's sha256 before its first row is read (once per
    /// process; an atomic load after that).
    pub(super) fn ensure_checked(&self, file: usize) -> Result<()> {
        if !self.sha256 || self.checked[file].load(Ordering::Acquire) {
            return Ok(());
        }
        if let Some(want) = &self.expect[file].sha256 {
            integrity::check_sha256(&self.files[file].path, want)?;
        }
        self.checked[file].store(true, Ordering::Release);
        Ok(())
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
    /// An error naming the first pseudo-label shard without a `confidence` column, for a
    /// loader asked to deliver confidences.
    pub fn check_confidence(&self) -> Result<()> {
        for s in &self.sources {
            if let Some(j) = &s.depth_from
                && let Some(&f) = j
                    .files
                    .iter()
                    .find(|&&f| !self.files[f].has[Col::Confidence as usize])
            {
                return Err(CoreError::Invalid(format!(
                    "{}: this pseudo-label shard has no confidence column, which the confidence \
                     controls need (label the generation with pseudo.confidence = flip or mc_dropout)",
                    self.files[f].path.display()
                )));
            }
        }
        Ok(())
    }
    /// Stored (height, width) of a row.
    pub fn size(&self, row: u64) -> (usize, usize) {
        let [h, w] = self.meta.sizes[row as usize];
        (h as usize, w as usize)
    }
    pub fn source_of(&self, row: u64) -> usize {
        self.sources.partition_point(|s| s.first <= row) - 1
    }
    /// The record batch holding a row, as one number (file in the high half, batch in the low).
    pub(super) fn block_of(&self, row: u64) -> u64 {
        let l = self.locate(row);
        ((l.file as u64) << 32) | l.batch as u64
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
fn join(dp: &Path, s: &SourceSpec, meta: &RowMeta, first: u64, rows: u64, files: &mut Files) -> Result<Join> {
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

/// `e`, or the [`CoreError::Verify`] of a listed shard that differs from its manifest, which
/// is then the cause: the shard `e` names when it names one, else any of the sources'. Runs
/// only on failure (and files already checked in this process are not hashed again).
pub(super) fn explain(specs: &[SourceSpec], e: CoreError) -> CoreError {
    if matches!(
        e,
        CoreError::Verify { .. } | CoreError::NotFound { .. } | CoreError::Io { .. }
    ) || !integrity::sha256_enabled()
    {
        return e;
    }
    let mut all = Vec::new();
    for s in specs {
        for dir in std::iter::once(&s.path).chain(s.depth_from.as_ref()) {
            all.extend(split_files(dir).unwrap_or_default());
        }
    }
    let named = match &e {
        CoreError::Shard { path, .. } => all.iter().position(|(p, _)| p == path),
        _ => None,
    };
    let suspects = match named {
        Some(i) => &all[i..=i],
        None => &all[..],
    };
    for (p, x) in suspects {
        if let Err(v @ CoreError::Verify { .. }) = integrity::check(p, x) {
            return v;
        }
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loader::Loader;
    use crate::loader::test_support::{opts, source, write_split};
    use crate::shard::Compression;

    #[test]
    fn truncated_shard_is_named() {
        let dir = crate::scratch::ScratchDir::new();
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
    fn a_symlink_leading_out_of_the_split_is_refused() {
        let dir = crate::scratch::ScratchDir::new();
        let split = dir.path().join("split");
        let outside = dir.path().join("outside");
        write_split(&split, 6, 3, 3, Compression::None, true);
        std::fs::create_dir(&outside).unwrap();
        let p = split.join("part-00001.arrow");
        std::fs::rename(&p, outside.join("x.arrow")).unwrap();
        std::os::unix::fs::symlink(outside.join("x.arrow"), &p).unwrap();
        let e = Dataset::open(&[source(&split)]).err().unwrap().to_string();
        assert!(
            e.contains("leads out of") && e.contains("part-00001.arrow"),
            "{e}"
        );
        // a link that stays inside the split is followed
        std::fs::rename(outside.join("x.arrow"), split.join("real.arrow")).unwrap();
        std::fs::remove_file(&p).unwrap();
        std::os::unix::fs::symlink("real.arrow", &p).unwrap();
        assert_eq!(Dataset::open(&[source(&split)]).unwrap().num_rows(), 6);
    }

    #[test]
    fn manifest_gates_the_split() {
        let dir = crate::scratch::ScratchDir::new();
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
