//! Small splits written with the crate's own writers, for the loader's tests.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{BinaryArray, RecordBatch};

use super::{LoaderOptions, SourceSpec};
use crate::shard::codec::{DEPTH_ENCODING_KEY, IMAGE_ENCODING_KEY, RAW_ZSTD, ZSTD};
use crate::shard::writer::samples_to_batch;
use crate::shard::{Compression, Sample, ShardWriter, sample_schema};

/// A row of an `h`×`w` frame with unit intrinsics: the fields the loader reads, the rest fixed.
pub(crate) fn sample(
    key: String,
    frame: i32,
    (h, w): (usize, usize),
    image: Vec<u8>,
    depth: Option<Vec<u16>>,
) -> Sample {
    let side = key.rsplit_once(' ').map_or("", |(_, s)| s).to_string();
    Sample {
        key,
        drive: "d".into(),
        frame,
        side,
        height: h as i32,
        width: w as i32,
        native_height: h as i32,
        native_width: w as i32,
        fx: 1.0,
        fy: 1.0,
        cx: 1.0,
        cy: 1.0,
        image,
        depth,
    }
}

/// `n` rows of 6x8 images in shards of `per_shard` rows and batches of `per_batch`, with a
/// manifest. Row i's image bytes are `i % 256`; its depth `i + 1`, null for every fifth row.
pub(crate) fn write_split(
    dir: &Path,
    n: usize,
    per_shard: usize,
    per_batch: usize,
    c: Compression,
    depth: bool,
) {
    write_split_with(dir, n, per_shard, per_batch, c, depth, false)
}

/// As [`write_split`] in an uncompressed file with every image and depth cell one zstd frame
/// of its bytes (`image_encoding` = `zstd`, `depth_encoding` = `raw_zstd`).
pub(crate) fn write_cell_split(dir: &Path, n: usize, per_shard: usize, per_batch: usize) {
    write_split_with(dir, n, per_shard, per_batch, Compression::None, true, true)
}

fn write_split_with(
    dir: &Path,
    n: usize,
    per_shard: usize,
    per_batch: usize,
    c: Compression,
    depth: bool,
    cells: bool,
) {
    std::fs::create_dir_all(dir).unwrap();
    let (h, w) = (6usize, 8usize);
    let mut meta = HashMap::new();
    if cells {
        meta.insert(IMAGE_ENCODING_KEY.to_string(), ZSTD.to_string());
        meta.insert(DEPTH_ENCODING_KEY.to_string(), RAW_ZSTD.to_string());
    }
    let mut entries = Vec::new();
    for (si, chunk) in (0..n).collect::<Vec<_>>().chunks(per_shard).enumerate() {
        let name = format!("part-{si:05}.arrow");
        let p = dir.join(&name);
        let mut wr = ShardWriter::create(&p, sample_schema(depth, meta.clone()), c).unwrap();
        for b in chunk.chunks(per_batch) {
            let rows: Vec<Sample> = b
                .iter()
                .map(|&i| {
                    let depth = (depth && i % 5 != 4).then(|| vec![(i + 1) as u16; h * w]);
                    sample(
                        format!("d {i:010} l"),
                        i as i32,
                        (h, w),
                        vec![(i % 256) as u8; h * w * 3],
                        depth,
                    )
                })
                .collect();
            if cells {
                let b = samples_to_batch(&rows, wr.schema()).unwrap();
                let frame = |v: &[u8]| zstd::bulk::compress(v, 1).unwrap();
                let image = BinaryArray::from_iter_values(rows.iter().map(|r| frame(&r.image)));
                let depth = BinaryArray::from_iter(rows.iter().map(|r| {
                    r.depth
                        .as_ref()
                        .map(|d| frame(&d.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()))
                }));
                let mut cols = b.columns().to_vec();
                let n = cols.len();
                cols[n - 2] = Arc::new(image);
                cols[n - 1] = Arc::new(depth);
                wr.write(&RecordBatch::try_new(wr.schema().clone(), cols).unwrap())
                    .unwrap();
            } else {
                wr.write_samples(&rows).unwrap();
            }
        }
        let rows = wr.finish().unwrap();
        let bytes = std::fs::metadata(&p).unwrap().len();
        entries.push(serde_json::json!({"file": name, "rows": rows, "bytes": bytes}));
    }
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::json!({"shards": entries}).to_string(),
    )
    .unwrap();
}

pub(crate) fn opts() -> LoaderOptions {
    LoaderOptions {
        batch_size: 3,
        threads: 2,
        normalize: None,
        ..Default::default()
    }
}

/// A source of weight 1 without a pseudo-label generation.
pub(crate) fn source(path: &Path) -> SourceSpec {
    SourceSpec {
        path: path.to_path_buf(),
        depth_from: None,
        weight: 1.0,
    }
}

/// A split of 6x8 rows with the given keys, one shard, batches of 4. Row i's image is
/// asymmetric (`(7i + 3x + c) % 256` at column x, channel c) and its depth `100i + x + 1`, so
/// a flip and a swap of two rows are both visible.
/// Finish `dir/part-00000.arrow` and list it, alone, in `dir/manifest.json`.
fn finish_one_shard(wr: ShardWriter, dir: &Path) {
    let n = wr.finish().unwrap();
    let bytes = std::fs::metadata(dir.join("part-00000.arrow")).unwrap().len();
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::json!({"shards": [{"file": "part-00000.arrow", "rows": n, "bytes": bytes}]}).to_string(),
    )
    .unwrap();
}

pub(crate) fn write_keyed_split(dir: &Path, keys: &[String]) {
    std::fs::create_dir_all(dir).unwrap();
    let (h, w) = (6usize, 8usize);
    let p = dir.join("part-00000.arrow");
    let mut wr = ShardWriter::create(&p, sample_schema(true, HashMap::new()), Compression::None).unwrap();
    let rows: Vec<Sample> = keys
        .iter()
        .enumerate()
        .map(|(i, k)| {
            let stem = k.rsplit_once(' ').map_or(k.as_str(), |(s, _)| s);
            let frame = stem.rsplit(' ').next().and_then(|f| f.parse().ok()).unwrap_or(0);
            let image = (0..h * w * 3)
                .map(|j| ((7 * i + 3 * ((j / 3) % w) + j % 3) % 256) as u8)
                .collect();
            let depth = (0..h * w).map(|j| (100 * i + j % w + 1) as u16).collect();
            sample(k.clone(), frame, (h, w), image, Some(depth))
        })
        .collect();
    for b in rows.chunks(4) {
        wr.write_samples(b).unwrap();
    }
    finish_one_shard(wr, dir);
}

/// A split of `h`×`w` rows with the given keys and no depth column, in one shard, and a
/// pseudo-label generation for it in `generation` (one lz4 shard and a manifest, with a
/// confidence column). Row i's image is `(11i + 5y + 3x + c) % 256`, its pseudo depth
/// `1 + i + (y·w + x)/64` metres and its confidence `((i + y + x) % 11) / 10`, so the rows
/// differ from each other at every pixel. Returns the [`SourceSpec`] joining the two.
pub(crate) fn write_pseudo_split(
    dir: &Path,
    generation: &Path,
    keys: &[String],
    (h, w): (usize, usize),
) -> SourceSpec {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::create_dir_all(generation).unwrap();
    let p = dir.join("part-00000.arrow");
    let mut wr = ShardWriter::create(&p, sample_schema(false, HashMap::new()), Compression::None).unwrap();
    let rows: Vec<Sample> = keys
        .iter()
        .enumerate()
        .map(|(i, k)| {
            let image = (0..h * w * 3)
                .map(|j| {
                    let (y, x, c) = (j / (3 * w), (j / 3) % w, j % 3);
                    ((11 * i + 5 * y + 3 * x + c) % 256) as u8
                })
                .collect();
            sample(k.clone(), i as i32, (h, w), image, None)
        })
        .collect();
    wr.write_samples(&rows).unwrap();
    finish_one_shard(wr, dir);
    let name = crate::shard::naming::pseudo_name(0, 1, 0);
    let gp = generation.join(&name);
    let mut pw = crate::pseudo::PseudoWriter::create(&gp, h, w, Compression::Lz4, HashMap::new()).unwrap();
    let plane = h * w;
    let depth: Vec<f32> = (0..keys.len() * plane)
        .map(|j| 1.0 + (j / plane) as f32 + (j % plane) as f32 / 64.0)
        .collect();
    let conf: Vec<f32> = (0..keys.len() * plane)
        .map(|j| ((j / plane + (j % plane) / w + j % w) % 11) as f32 / 10.0)
        .collect();
    pw.write(keys, &depth, Some(&conf)).unwrap();
    let n = pw.finish().unwrap();
    let bytes = std::fs::metadata(&gp).unwrap().len();
    std::fs::write(
        generation.join("manifest.json"),
        serde_json::json!({"shards": [{"file": name, "rows": n, "bytes": bytes}]}).to_string(),
    )
    .unwrap();
    SourceSpec {
        path: dir.to_path_buf(),
        depth_from: Some(generation.to_path_buf()),
        weight: 1.0,
    }
}
