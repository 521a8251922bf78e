//! The footer and flatbuffer walk: where every record batch's loader columns lie.

use std::fs::File;
use std::path::Path;

use arrow_schema::{DataType, Schema};

use super::{BatchLoc, COL_NAMES, Codec, ColLoc, Kind, NCOL, Range, ShardFile, read_at, sherr};
use crate::error::{CoreError, Result};

/// (field nodes, buffers) a column of this type occupies in a record batch message. Columns
/// the loader skips still take their places, so every type that can precede one it reads
/// must be counted.
fn layout(dt: &DataType) -> Option<(usize, usize)> {
    use DataType::*;
    Some(match dt {
        Null => (1, 0),
        Boolean
        | Int8
        | Int16
        | Int32
        | Int64
        | UInt8
        | UInt16
        | UInt32
        | UInt64
        | Float16
        | Float32
        | Float64
        | Timestamp(_, _)
        | Date32
        | Date64
        | Time32(_)
        | Time64(_)
        | Duration(_)
        | Interval(_)
        | Decimal32(_, _)
        | Decimal64(_, _)
        | Decimal128(_, _)
        | Decimal256(_, _)
        | FixedSizeBinary(_)
        | Dictionary(_, _) => (1, 2),
        Utf8 | Binary | LargeUtf8 | LargeBinary => (1, 3),
        List(f) | LargeList(f) | Map(f, _) => {
            let (n, b) = layout(f.data_type())?;
            (n + 1, b + 2)
        }
        FixedSizeList(f, _) => {
            let (n, b) = layout(f.data_type())?;
            (n + 1, b + 1)
        }
        Struct(fs) => {
            let mut acc = (1, 1);
            for f in fs {
                let (n, b) = layout(f.data_type())?;
                acc = (acc.0 + n, acc.1 + b);
            }
            acc
        }
        _ => return None,
    })
}

/// For each column the loader wants: (field node index, first buffer index, kind).
type Plan = [Option<(usize, usize, Kind)>; NCOL];

fn column_plan(schema: &Schema, path: &Path) -> Result<Plan> {
    let mut plan = [None; NCOL];
    let (mut node, mut buf) = (0usize, 0usize);
    for field in schema.fields() {
        let want = COL_NAMES.iter().position(|n| *n == field.name());
        if let Some(i) = want {
            let kind = match (i, field.data_type()) {
                (0, DataType::Utf8) => Kind::Var { wide: false },
                (0, DataType::LargeUtf8) => Kind::Var { wide: true },
                (1 | 2, DataType::Int32) => Kind::Fixed { width: 4 },
                (3..=5, DataType::Binary) => Kind::Var { wide: false },
                (3..=5, DataType::LargeBinary) => Kind::Var { wide: true },
                (_, dt) => {
                    return Err(sherr(
                        path,
                        format!(
                            "column {} has type {dt}, which the loader cannot read",
                            field.name()
                        ),
                    ));
                }
            };
            plan[i] = Some((node, buf, kind));
        }
        match layout(field.data_type()) {
            Some((n, b)) => {
                node += n;
                buf += b;
            }
            None => {
                // Columns after an unsupported one cannot be located; fine if we need none of them.
                if plan.iter().filter(|p| p.is_some()).count()
                    < schema
                        .fields()
                        .iter()
                        .filter(|f| COL_NAMES.contains(&f.name().as_str()))
                        .count()
                {
                    return Err(sherr(
                        path,
                        format!(
                            "column {} has unsupported type {}",
                            field.name(),
                            field.data_type()
                        ),
                    ));
                }
                break;
            }
        }
    }
    Ok(plan)
}

/// Read a shard's footer and every record batch's metadata message (not the bodies).
pub(crate) fn parse_shard(path: &Path) -> Result<ShardFile> {
    let f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    let size = f.metadata().map_err(|e| CoreError::io(path, e))?.len();
    if size < 18 {
        return Err(sherr(
            path,
            format!("not an Arrow IPC file: only {size} bytes (truncated?)"),
        ));
    }
    if read_at(&f, path, 0, 6)? != b"ARROW1" {
        return Err(sherr(path, "not an Arrow IPC file (bad leading magic)"));
    }
    let mut tail = [0u8; 10];
    tail.copy_from_slice(&read_at(&f, path, size - 10, 10)?);
    let footer_len = arrow_ipc::reader::read_footer_length(tail).map_err(|e| {
        sherr(
            path,
            format!("no Arrow IPC footer (truncated or unfinished file?): {e}"),
        )
    })? as u64;
    if footer_len.saturating_add(18) > size {
        return Err(sherr(
            path,
            format!("footer length {footer_len} exceeds the file size {size} (corrupt)"),
        ));
    }
    let data_end = size - 10 - footer_len;
    let fb = read_at(&f, path, data_end, footer_len)?;
    let footer = arrow_ipc::root_as_footer(&fb).map_err(|e| sherr(path, format!("corrupt footer: {e}")))?;
    let schema = footer
        .schema()
        .ok_or_else(|| sherr(path, "footer has no schema"))
        .and_then(|s| {
            arrow_ipc::convert::try_fb_to_schema(s).map_err(|e| sherr(path, format!("corrupt schema: {e}")))
        })?;
    let plan = column_plan(&schema, path)?;
    let depth_encoding = crate::shard::codec::DepthEncoding::from_metadata(
        schema
            .metadata()
            .get(crate::shard::schema::DEPTH_ENCODING_KEY)
            .map(String::as_str),
    )
    .map_err(|e| sherr(path, e))?;
    let confidence_zstd = crate::shard::codec::confidence_is_zstd(
        schema
            .metadata()
            .get(crate::shard::schema::CONFIDENCE_ENCODING_KEY)
            .map(String::as_str),
    )
    .map_err(|e| sherr(path, e))?;
    let image_zstd = crate::shard::codec::image_is_zstd(
        schema
            .metadata()
            .get(crate::shard::schema::IMAGE_ENCODING_KEY)
            .map(String::as_str),
    )
    .map_err(|e| sherr(path, e))?;
    let blocks = footer
        .recordBatches()
        .ok_or_else(|| sherr(path, "footer lists no record batches"))?;
    let mut batches = Vec::with_capacity(blocks.len());
    let mut starts = vec![0u64];
    for (bi, block) in blocks.iter().enumerate() {
        let bad = |m: String| sherr(path, format!("record batch {bi}: {m}"));
        let (off, meta_len, body_len) = (block.offset(), block.metaDataLength() as i64, block.bodyLength());
        let end = off.checked_add(meta_len).and_then(|e| e.checked_add(body_len));
        if off < 8 || meta_len < 8 || body_len < 0 || end.is_none_or(|e| e as u64 > data_end) {
            return Err(bad(format!(
                "block at {off} (+{meta_len}+{body_len}) lies outside the data (truncated or corrupt)"
            )));
        }
        let meta = read_at(&f, path, off as u64, meta_len as u64)?;
        let batch = parse_batch(&meta, &plan, off as u64 + meta_len as u64, body_len as u64).map_err(bad)?;
        let Some(next) = starts.last().and_then(|s| s.checked_add(batch.rows)) else {
            return Err(bad(format!(
                "row count {} overflows the file's (corrupt)",
                batch.rows
            )));
        };
        starts.push(next);
        batches.push(batch);
    }
    let mut has = [false; NCOL];
    for (i, p) in plan.iter().enumerate() {
        has[i] = p.is_some();
    }
    Ok(ShardFile {
        path: path.to_path_buf(),
        batches,
        starts,
        has,
        depth_encoding,
        confidence_zstd,
        image_zstd,
    })
}

/// The column locations of one record batch from its metadata block (at least 8 bytes); its
/// body starts at `body` and has `body_len` bytes, already checked to lie inside the file.
/// Errors are messages for the caller to prefix with the file and batch.
fn parse_batch(meta: &[u8], plan: &Plan, body: u64, body_len: u64) -> std::result::Result<BatchLoc, String> {
    let word = |i: usize| i32::from_le_bytes([meta[i], meta[i + 1], meta[i + 2], meta[i + 3]]);
    // Both words exist (the caller checked the length). Since IPC 0.15 a continuation marker
    // precedes the length.
    let (start, n) = if meta[..4] == [0xFF; 4] {
        (8usize, word(4))
    } else {
        (4usize, word(0))
    };
    if n < 0 || start + n as usize > meta.len() {
        return Err(format!("metadata length {n} is inconsistent (corrupt)"));
    }
    let msg = arrow_ipc::root_as_message(&meta[start..start + n as usize])
        .map_err(|e| format!("corrupt message: {e}"))?;
    let rb = msg
        .header_as_record_batch()
        .ok_or_else(|| "block is not a record batch".to_string())?;
    let codec = match rb.compression().map(|c| c.codec()) {
        None => None,
        Some(arrow_ipc::CompressionType::LZ4_FRAME) => Some(Codec::Lz4),
        Some(arrow_ipc::CompressionType::ZSTD) => Some(Codec::Zstd),
        Some(c) => return Err(format!("unsupported compression {c:?}")),
    };
    let nodes = rb.nodes().ok_or_else(|| "no field nodes".to_string())?;
    let bufs = rb.buffers().ok_or_else(|| "no buffers".to_string())?;
    let mut cols = [None; NCOL];
    for (ci, p) in plan.iter().enumerate() {
        let Some((ni, b0, kind)) = *p else { continue };
        let nb = match kind {
            Kind::Var { .. } => 3,
            Kind::Fixed { .. } => 2,
        };
        if ni >= nodes.len() || b0 + nb > bufs.len() {
            return Err(format!(
                "column {} is missing from the message (corrupt)",
                COL_NAMES[ci]
            ));
        }
        let node = nodes.get(ni);
        let mut r = [Range::default(); 3];
        for (k, slot) in r.iter_mut().enumerate().take(nb) {
            let b = bufs.get(b0 + k);
            let (bo, bl) = (b.offset(), b.length());
            if bo < 0 || bl < 0 || bo.checked_add(bl).is_none_or(|e| e as u64 > body_len) {
                return Err(format!(
                    "column {} buffer {k} lies outside the batch body (corrupt)",
                    COL_NAMES[ci]
                ));
            }
            *slot = Range {
                off: body + bo as u64,
                len: bl as u64,
            };
        }
        if node.length() != rb.length() || node.null_count() < 0 {
            return Err(format!(
                "column {} has {} rows, the batch {}",
                COL_NAMES[ci],
                node.length(),
                rb.length()
            ));
        }
        cols[ci] = Some(ColLoc {
            kind,
            len: node.length() as u64,
            nulls: node.null_count() as u64,
            bufs: r,
        });
    }
    if rb.length() < 0 {
        return Err("negative row count".into());
    }
    Ok(BatchLoc {
        rows: rb.length() as u64,
        codec,
        cols,
    })
}
