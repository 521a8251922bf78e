//! The reader against arrow-rs's `FileReader` on every shard kind mde writes, and on
//! corrupted files.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BinaryArray, Int32Array, LargeBinaryArray, LargeStringArray, RecordBatch, StringArray,
};
use arrow_ipc::reader::FileReader;
use arrow_schema::{DataType, Field, Schema};

use super::*;
use crate::loader::test_support::sample;
use crate::pseudo::PseudoWriter;
use crate::shard::{Compression, Sample, ShardWriter, sample_schema};

const CODECS: [Compression; 3] = [Compression::None, Compression::Lz4, Compression::Zstd];

/// A prepared shard: batches of `per_batch` rows of 7x11 images whose bytes differ per row and
/// pixel, depth null on every third row (or no depth column at all).
fn prepared(path: &Path, c: Compression, n: usize, per_batch: usize, depth: bool) {
    prepared_with(path, c, n, per_batch, depth, |i, j| (i * 31 + j * 7) as u8);
}

/// [`prepared`] with the image bytes `pixel(row, byte)`.
fn prepared_with(
    path: &Path,
    c: Compression,
    n: usize,
    per_batch: usize,
    depth: bool,
    pixel: impl Fn(usize, usize) -> u8,
) {
    let (h, w) = (7usize, 11usize);
    let mut wr = ShardWriter::create(path, sample_schema(depth, HashMap::new()), c).unwrap();
    let rows: Vec<Sample> = (0..n)
        .map(|i| {
            let key = format!("drive_{i:03} {i:010} {}", if i % 2 == 0 { "l" } else { "r" });
            let image = (0..h * w * 3).map(|j| pixel(i, j)).collect();
            let depth =
                (depth && i % 3 != 2).then(|| (0..h * w).map(|j| (i * 1000 + j * 13) as u16).collect());
            sample(key, i as i32, (h, w), image, depth)
        })
        .collect();
    for b in rows.chunks(per_batch) {
        wr.write_samples(b).unwrap();
    }
    wr.finish().unwrap();
}

/// A pseudo-label shard as the labelling command writes it, in batches of 3.
fn pseudo(path: &Path, c: Compression, n: usize, confidence: bool) {
    let (h, w) = (5usize, 9usize);
    let mut wr = PseudoWriter::create(path, h, w, c, HashMap::new()).unwrap();
    for start in (0..n).step_by(3) {
        let keys: Vec<String> = (start..n.min(start + 3)).map(|i| format!("k{i:05}")).collect();
        let depth: Vec<f32> = (0..keys.len() * h * w)
            .map(|j| 1.0 + ((start * 97 + j * 31) % 400) as f32 * 0.2)
            .collect();
        let conf: Vec<f32> = (0..keys.len() * h * w).map(|j| (j % 11) as f32 / 10.0).collect();
        wr.write(&keys, &depth, confidence.then_some(&conf[..])).unwrap();
    }
    wr.finish().unwrap();
}

/// A shard with 64-bit offsets (`large_utf8`/`large_binary`), which the reader also supports.
fn wide(path: &Path, c: Compression, n: usize) {
    let schema = Arc::new(Schema::new(vec![
        Field::new("key", DataType::LargeUtf8, false),
        Field::new("height", DataType::Int32, false),
        Field::new("width", DataType::Int32, false),
        Field::new("image", DataType::LargeBinary, false),
        Field::new("depth", DataType::LargeBinary, true),
    ]));
    let mut wr = ShardWriter::create(path, (*schema).clone(), c).unwrap();
    for start in (0..n).step_by(4) {
        let r: Vec<usize> = (start..n.min(start + 4)).collect();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(LargeStringArray::from_iter_values(
                r.iter().map(|i| format!("w{i}")),
            )),
            Arc::new(Int32Array::from_value(2, r.len())),
            Arc::new(Int32Array::from_value(3, r.len())),
            Arc::new(LargeBinaryArray::from_iter_values(
                r.iter().map(|&i| vec![i as u8; 18]),
            )),
            Arc::new(LargeBinaryArray::from_iter(
                r.iter().map(|&i| (i % 2 == 0).then(|| vec![(i * 3) as u8; 12])),
            )),
        ];
        wr.write(&RecordBatch::try_new(schema.clone(), cols).unwrap())
            .unwrap();
    }
    wr.finish().unwrap();
}

/// Cell `row` of a binary or utf8 column as bytes (`None` = null).
fn cell(a: &dyn Array, row: usize) -> Option<Vec<u8>> {
    if a.is_null(row) {
        return None;
    }
    let any = a.as_any();
    Some(if let Some(a) = any.downcast_ref::<BinaryArray>() {
        a.value(row).to_vec()
    } else if let Some(a) = any.downcast_ref::<StringArray>() {
        a.value(row).as_bytes().to_vec()
    } else if let Some(a) = any.downcast_ref::<LargeBinaryArray>() {
        a.value(row).to_vec()
    } else if let Some(a) = any.downcast_ref::<LargeStringArray>() {
        a.value(row).as_bytes().to_vec()
    } else {
        panic!("unexpected column type {}", a.data_type())
    })
}

/// Every cell the loader reads, through the reader, equals arrow-rs's decoding; returns the
/// number of null depth cells seen.
fn same_as_arrow(path: &Path) -> usize {
    let rr = RowReader::open(path).unwrap();
    let fr = FileReader::try_new(std::fs::File::open(path).unwrap(), None).unwrap();
    let schema = fr.schema();
    let mut row = 0u64;
    let mut sizes = Vec::new();
    let mut nulls = 0;
    let mut buf = Vec::new();
    for b in fr {
        let b = b.unwrap();
        for name in ["key", "image", "depth"] {
            let Ok(ci) = schema.index_of(name) else {
                assert!(
                    RowReader::open(path)
                        .unwrap()
                        .read_cell(0, name, &mut buf)
                        .is_err()
                );
                continue;
            };
            for r in 0..b.num_rows() {
                let want = cell(b.column(ci).as_ref(), r);
                let present = rr.read_cell(row + r as u64, name, &mut buf).unwrap();
                assert_eq!(
                    present.then(|| buf.clone()),
                    want,
                    "{} {name} row {}",
                    path.display(),
                    row
                );
                nulls += usize::from(name == "depth" && want.is_none());
            }
        }
        let i32s = |n: &str| {
            let a = b.column(schema.index_of(n).unwrap()).clone();
            a.as_any().downcast_ref::<Int32Array>().unwrap().values().to_vec()
        };
        sizes.extend(i32s("height").into_iter().zip(i32s("width")));
        row += b.num_rows() as u64;
    }
    assert_eq!(rr.num_rows(), row);
    assert_eq!(rr.sizes().unwrap(), sizes);
    nulls
}

#[test]
fn rows_match_arrow_rs_on_every_shard_kind() {
    let dir = crate::scratch::ScratchDir::new();
    let mut checked = 0;
    for c in CODECS {
        let p = dir.path().join(format!("prepared-{c:?}.arrow"));
        prepared(&p, c, 17, 4, true);
        assert_eq!(same_as_arrow(&p), 5, "{c:?}: rows 2, 5, 8, 11, 14 have no depth");
        // One row per batch (prepare-kitti's default): zstd's cells take the direct path.
        let p = dir.path().join(format!("one-row-{c:?}.arrow"));
        prepared(&p, c, 7, 1, true);
        assert_eq!(same_as_arrow(&p), 2, "{c:?}: rows 2, 5 have no depth");
        let p = dir.path().join(format!("unlabeled-{c:?}.arrow"));
        prepared(&p, c, 9, 16, false);
        same_as_arrow(&p);
        for conf in [false, true] {
            let p = dir.path().join(format!("pseudo-{c:?}-{conf}.arrow"));
            pseudo(&p, c, 10, conf);
            let want = crate::shard::codec::DepthEncoding::written(c);
            assert_eq!(parse_shard(&p).unwrap().depth_encoding, want);
            same_as_arrow(&p);
        }
        let p = dir.path().join(format!("wide-{c:?}.arrow"));
        wide(&p, c, 9);
        assert_eq!(same_as_arrow(&p), 4);
        checked += 1;
    }
    assert_eq!(checked, 3);
    // An empty shard (a labelling run that wrote nothing) has no rows to read.
    let p = dir.path().join("empty.arrow");
    PseudoWriter::create(&p, 2, 2, Compression::Zstd, HashMap::new())
        .unwrap()
        .finish()
        .unwrap();
    assert_eq!(RowReader::open(&p).unwrap().num_rows(), 0);
    let mut buf = Vec::new();
    assert!(
        RowReader::open(&p)
            .unwrap()
            .read_cell(0, "depth", &mut buf)
            .is_err()
    );
}

// --- corruption ------------------------------------------------------------------------------

/// The one place in `bytes[region]` where `find` occurs, overwritten with `with`.
fn patch(bytes: &mut [u8], region: std::ops::Range<usize>, find: &[u8], with: &[u8]) {
    let hits: Vec<usize> = (region.start..region.end.min(bytes.len()) - find.len() + 1)
        .filter(|&i| &bytes[i..i + find.len()] == find)
        .collect();
    assert_eq!(hits.len(), 1, "pattern {find:?} found {} times", hits.len());
    bytes[hits[0]..hits[0] + with.len()].copy_from_slice(with);
}

/// (offset, metadata length, body length) of each record batch, by arrow-rs, and the footer's
/// start.
fn blocks(bytes: &[u8]) -> (Vec<(i64, i32, i64)>, usize) {
    let n = bytes.len();
    let flen = arrow_ipc::reader::read_footer_length(bytes[n - 10..].try_into().unwrap()).unwrap();
    let start = n - 10 - flen;
    let footer = arrow_ipc::root_as_footer(&bytes[start..n - 10]).unwrap();
    let b = footer.recordBatches().unwrap();
    (
        b.iter()
            .map(|b| (b.offset(), b.metaDataLength(), b.bodyLength()))
            .collect(),
        start,
    )
}

/// (offset, length) of every buffer of batch 0, by arrow-rs, and its metadata's byte range.
fn buffers0(bytes: &[u8]) -> (Vec<(i64, i64)>, std::ops::Range<usize>) {
    let (off, meta_len, _) = blocks(bytes).0[0];
    let (a, b) = (off as usize, off as usize + meta_len as usize);
    let n = i32::from_le_bytes(bytes[a + 4..a + 8].try_into().unwrap()) as usize;
    let msg = arrow_ipc::root_as_message(&bytes[a + 8..a + 8 + n]).unwrap();
    let bufs = msg.header_as_record_batch().unwrap().buffers().unwrap();
    (bufs.iter().map(|x| (x.offset(), x.length())).collect(), a..b)
}

fn pair(a: i64, b: i64) -> Vec<u8> {
    [a.to_le_bytes(), b.to_le_bytes()].concat()
}

/// The error of opening the corrupted shard, or of reading every image and depth cell of it.
fn failure(path: &Path, bytes: &[u8]) -> String {
    std::fs::write(path, bytes).unwrap();
    let read_all = || -> Result<()> {
        let rr = RowReader::open(path)?;
        let mut buf = Vec::new();
        for r in 0..rr.num_rows() {
            rr.read_cell(r, "image", &mut buf)?;
            rr.read_cell(r, "depth", &mut buf)?;
        }
        Ok(())
    };
    let e = read_all().expect_err("a corrupt shard must not read").to_string();
    assert!(
        e.contains(&path.display().to_string()),
        "the error names the file: {e}"
    );
    e
}

#[test]
fn corrupt_footer_and_blocks_are_errors_naming_the_file() {
    let dir = crate::scratch::ScratchDir::new();
    let p = dir.path().join("s.arrow");
    prepared(&p, Compression::None, 8, 4, true);
    let good = std::fs::read(&p).unwrap();
    let n = good.len();
    let bad = dir.path().join("bad.arrow");

    let mut b = good.clone();
    b[n - 10..n - 6].copy_from_slice(&i32::MAX.to_le_bytes());
    assert!(failure(&bad, &b).contains("exceeds the file size"));

    let (blk, fstart) = blocks(&good);
    let mut b = good.clone();
    for x in &mut b[fstart..n - 10] {
        *x ^= 0x5A;
    }
    assert!(failure(&bad, &b).contains("corrupt footer"));

    // A block whose body runs past the end of the data, and one whose end overflows i64.
    let (off, ml, bl) = blk[1];
    let block = |o: i64, body: i64| {
        [
            &o.to_le_bytes()[..],
            &ml.to_le_bytes(),
            &[0u8; 4],
            &body.to_le_bytes(),
        ]
        .concat()
    };
    for (o, body) in [(off, bl + n as i64), (off, i64::MAX - 4), (-off, bl)] {
        let mut b = good.clone();
        patch(&mut b, fstart..n, &block(off, bl), &block(o, body));
        assert!(failure(&bad, &b).contains("lies outside the data"));
    }
}

#[test]
fn corrupt_buffers_and_offsets_are_errors_naming_the_file() {
    let dir = crate::scratch::ScratchDir::new();
    let p = dir.path().join("s.arrow");
    prepared(&p, Compression::None, 4, 2, true);
    let good = std::fs::read(&p).unwrap();
    let bad = dir.path().join("bad.arrow");
    let (bufs, meta) = buffers0(&good);
    // Batch 0's image values buffer: 2 rows of 7x11x3 bytes.
    let &(vo, vl) = bufs.iter().find(|b| b.1 == 2 * 231).unwrap();
    for (o, l) in [(vo, vl + (1 << 40)), (-8, vl), (vo, -1), (i64::MAX, vl)] {
        let mut b = good.clone();
        patch(&mut b, meta.clone(), &pair(vo, vl), &pair(o, l));
        assert!(failure(&bad, &b).contains("outside the batch body"), "{o} {l}");
    }
    // The image column's value offsets of batch 0, [0, 231, 462] as i32: decreasing, negative,
    // or past the values buffer.
    let body = meta.end as i64;
    let offsets: Vec<u8> = [0i32, 231, 462].iter().flat_map(|v| v.to_le_bytes()).collect();
    let region = (body as usize)..(body + vo) as usize;
    for want in [[0, 300, 200], [0, -5, 462], [0, 231, 463], [-1, 231, 462]] {
        let mut b = good.clone();
        let with: Vec<u8> = want.iter().flat_map(|v: &i32| v.to_le_bytes()).collect();
        patch(&mut b, region.clone(), &offsets, &with);
        assert!(failure(&bad, &b).contains("out of range"), "{want:?}");
    }
    // A row past its batch, asked of the primitives directly.
    let sf = parse_shard(&p).unwrap();
    let f = std::fs::File::open(&p).unwrap();
    let c = sf.batches[0].col(&p, Col::Image).unwrap();
    let e = read_var_row(&f, &p, c, 2, &mut Vec::<u8>::new())
        .unwrap_err()
        .to_string();
    assert!(e.contains("beyond the batch") && e.contains("s.arrow"), "{e}");
    let vc = VarCol::read(&f, &p, c, None).unwrap();
    assert!(vc.get(&p, 2).is_err() && vc.get(&p, 1).unwrap().is_some());
}

#[test]
fn corrupt_compressed_lengths_are_errors_not_aborts() {
    let dir = crate::scratch::ScratchDir::new();
    let bad = dir.path().join("bad.arrow");
    // Two-row and one-row batches (the latter decoded by the direct path under zstd).
    for (c, rows) in [
        (Compression::Lz4, 2),
        (Compression::Zstd, 2),
        (Compression::Zstd, 1),
    ] {
        let p = dir.path().join(format!("{c:?}-{rows}.arrow"));
        // A row's 231 bytes of the usual pattern do not compress (the writer would store them
        // as they are): images of few values here.
        prepared_with(&p, c, 4, rows, true, |i, j| ((i + j / 16) % 3) as u8);
        let good = std::fs::read(&p).unwrap();
        let (bufs, meta) = buffers0(&good);
        let body = meta.end;
        // Each compressed buffer starts with its uncompressed length; the image values of batch
        // 0 hold 231 bytes a row. Claim (far) more, or less.
        // The image column's three buffers come before the depth column's (the last three).
        let (vo, _) = bufs[bufs.len() - 4];
        let at = body + vo as usize;
        let size = 231 * rows as i64;
        assert_eq!(good[at..at + 8], size.to_le_bytes(), "{c:?}");
        for claim in [1i64 << 62, 1 << 33, size - 1, size + 1, -7] {
            let mut b = good.clone();
            b[at..at + 8].copy_from_slice(&claim.to_le_bytes());
            let e = failure(&bad, &b);
            assert!(e.contains("corrupt"), "{c:?} {claim}: {e}");
        }
    }
}

/// A seeded campaign of random corruptions (bit flips, zeroed or random runs, truncation) of
/// every shard kind and codec: opening and reading every cell (and, for pseudo-label shards,
/// `read_pseudo`'s decode) either succeeds or fails with an error naming the file, never a
/// panic (this profile checks overflow too) or an out-of-bounds access.
#[test]
fn random_corruption_is_an_error_or_harmless_never_a_panic() {
    let dir = crate::scratch::ScratchDir::new();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move |n: usize| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % n.max(1) as u64) as usize
    };
    let (mut tried, mut failed) = (0, 0);
    for (ci, c) in CODECS.into_iter().enumerate() {
        type Write = Box<dyn Fn(&Path)>;
        let kinds: [(&str, Write); 4] = [
            ("prepared", Box::new(move |p| prepared(p, c, 10, 3, true))),
            ("one-row", Box::new(move |p| prepared(p, c, 6, 1, true))),
            ("pseudo", Box::new(move |p| pseudo(p, c, 7, true))),
            ("wide", Box::new(move |p| wide(p, c, 9))),
        ];
        for (name, write) in kinds {
            let good = dir.path().join(format!("{name}-{ci}.arrow"));
            write(&good);
            let orig = std::fs::read(&good).unwrap();
            let p = dir.path().join(format!("{name}-{ci}-bad.arrow"));
            for _ in 0..150 {
                let mut b = orig.clone();
                match next(4) {
                    0 => {
                        for _ in 0..1 + next(8) {
                            let i = next(b.len());
                            b[i] ^= 1 << next(8);
                        }
                    }
                    1 | 2 => {
                        let len = [1, 4, 8, 64, 512][next(5)].min(b.len());
                        let at = next(b.len() - len + 1);
                        let random = next(2) == 0;
                        for v in &mut b[at..at + len] {
                            *v = if random { next(256) as u8 } else { 0 };
                        }
                    }
                    _ => b.truncate(next(b.len())),
                }
                std::fs::write(&p, &b).unwrap();
                let read_all = || -> Result<()> {
                    let rr = RowReader::open(&p)?;
                    let mut buf = Vec::new();
                    for r in 0..rr.num_rows() {
                        let cols: &[&str] = if name == "pseudo" {
                            &["key", "depth"]
                        } else {
                            &["key", "image", "depth"]
                        };
                        for col in cols {
                            rr.read_cell(r, col, &mut buf)?;
                        }
                    }
                    rr.sizes()?;
                    if name == "pseudo" {
                        crate::pseudo::read_pseudo(&p)?;
                    }
                    Ok(())
                };
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(read_all));
                tried += 1;
                match r {
                    Err(_) => panic!("{name} {c:?}: a corrupt shard made the reader panic"),
                    Ok(Err(e)) => {
                        failed += 1;
                        let e = e.to_string();
                        assert!(e.contains(&p.display().to_string()), "{name} {c:?}: {e}");
                    }
                    Ok(Ok(())) => {}
                }
            }
        }
    }
    assert!(
        failed > tried / 4,
        "{failed} of {tried} corruptions detected at all"
    );
}
