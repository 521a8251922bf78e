//! `manifest.json`, the table of contents of a split or pseudo-label generation directory.
//!
//! Three Python writers produce it: `mde prepare-kitti` (`mde/kitti/prepare.py`, a prepared
//! split), `mde pseudo-label` (`mde/pseudo/label.py`, `kind: "pseudo-labels"`) and the test
//! fixtures of `mde/data/synth.py` (only `rows`, `complete` and `shards`). Only `shards` (each
//! with its `file`) is common to all, so every other field is optional; provenance whose shape
//! is the writer's own business (options, split lists, labelling config) stays JSON.
//! Rust only reads manifests: Python owns writing them.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use crate::error::{CoreError, Result};
use crate::shard::naming::{MANIFEST, is_temporary};
use crate::shard::schema::FORMAT_VERSION;

/// `kind` of a pseudo-label generation's manifest.
pub const PSEUDO_LABELS_KIND: &str = "pseudo-labels";

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Manifest {
    /// Layout version of the shards ([`FORMAT_VERSION`] when written).
    pub schema_version: Option<u32>,
    pub mde_version: Option<String>,
    /// The split's name (`train`, `val`, `test`, `pseudo`, `synthetic`...).
    pub split: Option<String>,
    /// `pseudo-labels` for a pseudo-label generation; absent for prepared splits.
    pub kind: Option<String>,
    /// How depth was made: `none`, `annotated`, `velodyne_camera_z`, `pseudo`...
    pub depth_source: Option<String>,
    /// Depth units per metre (256).
    pub depth_scale: Option<u32>,
    /// `[height, width]` of every stored image; null or absent when kept at native size.
    pub stored_size: Option<[u32; 2]>,
    /// Rows over all shards.
    pub rows: Option<u64>,
    /// False while a writer is still producing (or was killed producing) the directory.
    pub complete: Option<bool>,
    /// What a complete directory holds, fixed before the first shard is written.
    pub plan: Option<Plan>,
    /// In file order, which is row order.
    pub shards: Vec<ShardEntry>,
    /// Keys whose depth is null (test frames without annotated GT).
    #[serde(default)]
    pub null_depth_keys: Vec<String>,
    /// Pseudo-label generations: which generation, and of which source split and teacher.
    pub generation: Option<u64>,
    pub source_split: Option<String>,
    pub source_dir: Option<String>,
    pub source_manifest_sha256: Option<String>,
    pub teacher: Option<String>,
    pub checkpoint_sha256: Option<String>,
    pub teacher_generation: Option<u64>,
    pub config_hash: Option<String>,
    pub fingerprint: Option<String>,
    /// The confidence formula of a generation with confidences (null without).
    pub confidence: Option<String>,
    /// Prepared splits: where the frames came from.
    pub source_root: Option<String>,
    pub annotated_root: Option<String>,
    /// Writer options (compression, sizes, filters...), as the writer recorded them.
    pub options: Option<Value>,
    /// Everything else the writer recorded (split lists, labelling config...).
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Plan {
    pub rows: u64,
    pub n_shards: u64,
    pub keys_sha256: Option<String>,
}

/// One shard file, with what its writer promised about it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ShardEntry {
    /// File name inside the directory.
    pub file: String,
    pub rows: Option<u64>,
    /// Size in bytes: a mismatch means a truncated or replaced file.
    pub bytes: Option<u64>,
    pub sha256: Option<String>,
    /// Prepared splits: the shard's position in the plan.
    pub index: Option<u64>,
    /// Pseudo-label generations: the labelling process and its part number.
    pub rank: Option<u64>,
    pub part: Option<u64>,
    pub keys_sha256: Option<String>,
    pub first_key: Option<String>,
    #[serde(default)]
    pub null_depth_keys: Vec<String>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

impl Manifest {
    /// Read and [`validate`](Self::validate) the manifest of directory `dir`.
    pub fn read(dir: &Path) -> Result<Self> {
        resolve_entry(dir, MANIFEST)?;
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| CoreError::io(&path, e))?;
        let m = Self::parse(&text, &path)?;
        m.validate(&path)?;
        Ok(m)
    }

    /// Parse manifest text (`path` names it in errors). The two fields every reader needs are
    /// checked first, so their absence reads as such rather than as a serde message.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let v: Value = serde_json::from_str(text)
            .map_err(|e| CoreError::shard(path, format!("corrupt manifest: {e}")))?;
        let shards = v
            .get("shards")
            .and_then(Value::as_array)
            .ok_or_else(|| CoreError::shard(path, "manifest has no \"shards\" list"))?;
        if let Some(i) = shards
            .iter()
            .position(|e| !e.get("file").is_some_and(Value::is_string))
        {
            return Err(CoreError::shard(path, format!("shard entry {i} has no \"file\"")));
        }
        serde_json::from_value(v).map_err(|e| CoreError::shard(path, format!("corrupt manifest: {e}")))
    }

    /// Whether the directory is a pseudo-label generation.
    pub fn is_pseudo_labels(&self) -> bool {
        self.kind.as_deref() == Some(PSEUDO_LABELS_KIND)
    }

    /// The promises a reader relies on: the directory is complete, written by an mde that
    /// knows its layout, and its shard entries name distinct files inside it whose row counts
    /// add up to what the manifest and its plan say.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Err(CoreError::shard(path, m));
        if self.complete == Some(false) {
            return bad("split is incomplete (an interrupted prepare or labelling run?)".into());
        }
        if let Some(v) = self.schema_version
            && v > FORMAT_VERSION
        {
            return bad(format!(
                "schema_version {v} is newer than this mde reads ({FORMAT_VERSION}); upgrade mde"
            ));
        }
        let mut seen = HashSet::new();
        for (i, e) in self.shards.iter().enumerate() {
            let plain = !e.file.is_empty()
                && e.file != "."
                && e.file != ".."
                && !e.file.contains(['/', '\\', '\0'])
                && !is_temporary(&e.file);
            if !plain {
                return bad(format!(
                    "shard entry {i}: {:?} is not a finished shard's file name in this directory",
                    e.file
                ));
            }
            if !seen.insert(e.file.as_str()) {
                return bad(format!("shard entry {i}: {:?} is listed twice", e.file));
            }
        }
        let listed: Option<u64> = self.shards.iter().map(|e| e.rows).sum();
        if let (Some(total), Some(listed)) = (self.rows, listed)
            && total != listed
        {
            return bad(format!("rows is {total} but the shards hold {listed}"));
        }
        if let Some(p) = &self.plan
            && self.complete == Some(true)
        {
            if p.n_shards != self.shards.len() as u64 {
                return bad(format!(
                    "complete, but {} shards are listed where the plan has {}",
                    self.shards.len(),
                    p.n_shards
                ));
            }
            if let Some(total) = self.rows
                && total != p.rows
            {
                return bad(format!(
                    "complete, but {total} rows where the plan has {}",
                    p.rows
                ));
            }
        }
        Ok(())
    }

    /// Every shard's path under `dir`, in manifest (row) order.
    pub fn shard_paths(&self, dir: &Path) -> Vec<PathBuf> {
        self.shards.iter().map(|e| dir.join(&e.file)).collect()
    }
}

/// `dir/file` for a manifest entry that passed [`Manifest::validate`], once the file it resolves
/// to (through any symlinks) lies inside the resolved `dir`: a link planted in a dataset never
/// makes a reader open a file outside it (the Python readers share the rule, mde.format.paths).
/// A file that does not exist is returned as is: the reader then reports it missing.
pub fn resolve_entry(dir: &Path, file: &str) -> Result<PathBuf> {
    let path = dir.join(file);
    let Ok(real) = path.canonicalize() else {
        return Ok(path);
    };
    let root = dir.canonicalize().map_err(|e| CoreError::io(dir, e))?;
    if !real.starts_with(&root) {
        // the target is not named: an error message must not tell what lies outside
        return Err(CoreError::shard(
            &dir.join(MANIFEST),
            format!(
                "{file:?} is a symlink that leads out of {}; a dataset's files stay inside it",
                root.display()
            ),
        ));
    }
    Ok(path)
}

#[cfg(test)]
mod tests;
