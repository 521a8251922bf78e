//! Reading shards back: whole-file verification, schema metadata, prepared rows.
//! (Training reads rows one at a time through [`crate::loader`].)

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;

use arrow_array::{Array, BinaryArray, Float32Array, Int32Array, RecordBatch, StringArray};
use arrow_ipc::reader::FileReader;

use crate::error::{CoreError, Result};
use crate::shard::schema::{Sample, col};

/// Open a shard for reading; a file that is not Arrow IPC (or lost its footer) is named.
pub fn open(path: &Path) -> Result<FileReader<File>> {
    let f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    FileReader::try_new(f, None).map_err(|e| {
        CoreError::shard(
            path,
            format!("not a readable Arrow IPC file (truncated or corrupt?): {e}"),
        )
    })
}

/// Read every batch; fails on truncation or corrupt bodies. Returns the row count.
pub fn verify(path: &Path) -> Result<usize> {
    let mut n = 0;
    for b in open(path)? {
        n += b
            .map_err(|e| CoreError::shard(path, format!("corrupt record batch: {e}")))?
            .num_rows();
    }
    Ok(n)
}

pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    Ok(open(path)?
        .schema()
        .metadata()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect())
}

fn column<'a, T: 'static>(b: &'a RecordBatch, path: &Path, name: &str) -> Result<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| CoreError::shard(path, format!("column {name} missing or of the wrong type")))
}

pub fn batch_to_samples(b: &RecordBatch, path: &Path) -> Result<Vec<Sample>> {
    let key = column::<StringArray>(b, path, col::KEY)?;
    let drive = column::<StringArray>(b, path, col::DRIVE)?;
    let side = column::<StringArray>(b, path, col::SIDE)?;
    let ints = [
        col::FRAME,
        col::HEIGHT,
        col::WIDTH,
        col::NATIVE_HEIGHT,
        col::NATIVE_WIDTH,
    ]
    .iter()
    .map(|n| column::<Int32Array>(b, path, n))
    .collect::<Result<Vec<_>>>()?;
    let fl = [col::FX, col::FY, col::CX, col::CY]
        .iter()
        .map(|n| column::<Float32Array>(b, path, n))
        .collect::<Result<Vec<_>>>()?;
    let image = column::<BinaryArray>(b, path, col::IMAGE)?;
    let depth = if b.schema().field_with_name(col::DEPTH).is_ok() {
        Some(column::<BinaryArray>(b, path, col::DEPTH)?)
    } else {
        None
    };
    let mut out = Vec::with_capacity(b.num_rows());
    for r in 0..b.num_rows() {
        let d = depth.and_then(|d| {
            if d.is_null(r) {
                None
            } else {
                Some(
                    d.value(r)
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                )
            }
        });
        out.push(Sample {
            key: key.value(r).to_string(),
            drive: drive.value(r).to_string(),
            frame: ints[0].value(r),
            side: side.value(r).to_string(),
            height: ints[1].value(r),
            width: ints[2].value(r),
            native_height: ints[3].value(r),
            native_width: ints[4].value(r),
            fx: fl[0].value(r),
            fy: fl[1].value(r),
            cx: fl[2].value(r),
            cy: fl[3].value(r),
            image: image.value(r).to_vec(),
            depth: d,
        });
    }
    Ok(out)
}

/// Every row of a prepared shard; one listed in the manifest beside it is held to its entry
/// first (size, sha256 once per process, rows).
pub fn read_samples(path: &Path) -> Result<Vec<Sample>> {
    let expect = crate::shard::integrity::check_listed(path)?;
    let mut out = Vec::new();
    for b in open(path)? {
        let b = b.map_err(|e| CoreError::shard(path, format!("corrupt record batch: {e}")))?;
        out.extend(batch_to_samples(&b, path)?);
    }
    if let Some(e) = expect {
        e.check_rows(path, out.len() as u64)?;
    }
    Ok(out)
}
