//! Per-row random-access read time of the loader's own Arrow IPC row reader against arrow-rs,
//! on shards like prepared data (256x512 RGB + uint16 depth, 16 rows per batch; uncompressed and
//! zstd) and a pseudo-label shard (zstd cells), written here with the crate's own writers:
//!
//! * `own`: the loader's reader (`RowReader`: the same primitives, no column cache);
//! * `decoder`: arrow-rs's `FileDecoder` with column projection over a pread block: the footer
//!   read once, then per row the record batch's whole block (metadata + body) read into a
//!   reused buffer and only the needed columns decoded;
//! * `file_reader`: arrow-rs's `FileReader` with projection, `set_index` + `next` per row.
//!
//! The variants run interleaved, `ROUNDS` times on the same random rows; the table shows the
//! median per-row time and the median of same-round ratios against `own`. The files are in
//! the page cache (written just before), so these are CPU and memory-copy costs; from a cold
//! disk, the bytes read per row (one row's cells against the whole batch's) matter more.
//!
//! ```text
//! cargo run --release -p mde-core --example ipc_reader_timing [rows_per_shard] [rounds]
//! ```
use std::collections::HashMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use arrow_array::cast::AsArray;
use arrow_array::{Array, RecordBatch};
use arrow_buffer::Buffer;
use arrow_ipc::reader::{FileDecoder, FileReader, read_footer_length};
use mde_core::loader::RowReader;
use mde_core::pseudo::PseudoWriter;
use mde_core::shard::{Compression, Sample, ShardWriter, sample_schema};

const H: usize = 256;
const W: usize = 512;
const BATCH_ROWS: usize = 16;

/// A small deterministic generator (the crate's RNG is not public API).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> u32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 33) as u32
    }
}

/// An image with smooth structure and noise (so zstd compresses it like a photo, a little) and a
/// lidar-like depth map: about 5 % of pixels valid.
fn sample(i: usize, rng: &mut Lcg) -> Sample {
    let image = (0..H * W * 3)
        .map(|j| {
            let (y, x) = (j / (3 * W), (j / 3) % W);
            ((x / 3 + y / 2 + i * 5 + (j % 3) * 40) as u32 + rng.next() % 24) as u8
        })
        .collect();
    let depth = (0..H * W)
        .map(|_| {
            if rng.next().is_multiple_of(20) {
                256 * (5 + rng.next() % 75) as u16
            } else {
                0
            }
        })
        .collect();
    Sample {
        key: format!("2011_09_26_drive_0001_sync {i:010} l"),
        drive: "2011_09_26_drive_0001_sync".into(),
        frame: i as i32,
        side: "l".into(),
        height: H as i32,
        width: W as i32,
        native_height: 375,
        native_width: 1242,
        fx: 300.0,
        fy: 300.0,
        cx: 256.0,
        cy: 128.0,
        image,
        depth: Some(depth),
    }
}

fn write_prepared(path: &Path, c: Compression, rows: usize) {
    let mut w = ShardWriter::create(path, sample_schema(true, HashMap::new()), c).unwrap();
    let mut rng = Lcg(7);
    for start in (0..rows).step_by(BATCH_ROWS) {
        let b: Vec<Sample> = (start..rows.min(start + BATCH_ROWS))
            .map(|i| sample(i, &mut rng))
            .collect();
        w.write_samples(&b).unwrap();
    }
    w.finish().unwrap();
}

/// Dense smooth maps, as a teacher predicts them, in the labelling command's batches of 8.
fn write_pseudo(path: &Path, rows: usize) {
    let mut w = PseudoWriter::create(path, H, W, Compression::Zstd, HashMap::new()).unwrap();
    for start in (0..rows).step_by(8) {
        let keys: Vec<String> = (start..rows.min(start + 8))
            .map(|i| format!("2011_09_26_drive_0001_sync {i:010} l"))
            .collect();
        let depth: Vec<f32> = (0..keys.len() * H * W)
            .map(|j| {
                let (y, x) = ((j / W) % H, j % W);
                80.0 / (1.0 + y as f32 / 8.0) + (x as f32 * 0.01).sin()
            })
            .collect();
        w.write(&keys, &depth, None).unwrap();
    }
    w.finish().unwrap();
}

/// arrow-rs's `FileDecoder` over pread blocks: footer and each batch's row count read once.
struct Decoder {
    file: File,
    decoder: FileDecoder,
    blocks: Vec<arrow_ipc::Block>,
    starts: Vec<u64>,
    scratch: Vec<u8>,
}

impl Decoder {
    fn open(path: &Path, cols: &[&str]) -> Self {
        let file = File::open(path).unwrap();
        let size = file.metadata().unwrap().len();
        let mut tail = [0u8; 10];
        file.read_exact_at(&mut tail, size - 10).unwrap();
        let flen = read_footer_length(tail).unwrap();
        let mut fb = vec![0u8; flen];
        file.read_exact_at(&mut fb, size - 10 - flen as u64).unwrap();
        let footer = arrow_ipc::root_as_footer(&fb).unwrap();
        let schema = Arc::new(arrow_ipc::convert::try_fb_to_schema(footer.schema().unwrap()).unwrap());
        let proj = cols.iter().map(|c| schema.index_of(c).unwrap()).collect();
        let blocks: Vec<arrow_ipc::Block> = footer.recordBatches().unwrap().iter().copied().collect();
        let mut starts = vec![0u64];
        for b in &blocks {
            let mut meta = vec![0u8; b.metaDataLength() as usize];
            file.read_exact_at(&mut meta, b.offset() as u64).unwrap();
            let msg = arrow_ipc::root_as_message(&meta[8..]).unwrap();
            let n = msg.header_as_record_batch().unwrap().length() as u64;
            starts.push(starts.last().unwrap() + n);
        }
        let decoder = FileDecoder::new(schema, footer.version()).with_projection(proj);
        Self {
            file,
            decoder,
            blocks,
            starts,
            scratch: Vec::new(),
        }
    }

    /// The projected columns' cells of `row`, appended to `out`.
    fn read(&mut self, row: u64, out: &mut Vec<Vec<u8>>) {
        let (b, r) = batch_of(&self.starts, row);
        let blk = self.blocks[b];
        let len = blk.metaDataLength() as usize + blk.bodyLength() as usize;
        let mut v = std::mem::take(&mut self.scratch);
        v.resize(len, 0); // a reused buffer: no allocation or zeroing after the first row
        self.file.read_exact_at(&mut v, blk.offset() as u64).unwrap();
        let buf = Buffer::from_vec(v);
        let rb = self.decoder.read_record_batch(&blk, &buf).unwrap().unwrap();
        cells(&rb, r, out);
        drop(rb); // the arrays borrow `buf`: drop them to get the allocation back
        self.scratch = buf.into_vec().unwrap_or_default();
    }
}

fn cells(rb: &RecordBatch, r: usize, out: &mut Vec<Vec<u8>>) {
    for c in rb.columns() {
        let a = c.as_binary::<i32>();
        out.push(if a.is_null(r) {
            Vec::new()
        } else {
            a.value(r).to_vec()
        });
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut args = std::env::args().skip(1);
    let rows: usize = args.next().map_or(64, |s| s.parse().unwrap());
    let rounds: usize = args.next().map_or(5, |s| s.parse().unwrap());
    let dir = mde_core::scratch::ScratchDir::new();
    let shards = [
        (
            "prepared, uncompressed",
            "none.arrow",
            &["image", "depth"][..],
            200usize,
        ),
        ("prepared, zstd", "zstd.arrow", &["image", "depth"][..], 60),
        ("pseudo-label, zstd cells", "pseudo.arrow", &["depth"][..], 200),
    ];
    write_prepared(&dir.path().join("none.arrow"), Compression::None, rows);
    write_prepared(&dir.path().join("zstd.arrow"), Compression::Zstd, rows);
    write_pseudo(&dir.path().join("pseudo.arrow"), rows);

    println!(
        "{rows} rows per shard, {BATCH_ROWS} per batch (pseudo: 8), {H}x{W}; {rounds} interleaved rounds; median ms/row"
    );
    println!(
        "{:<26} {:>11} {:>10} {:>11} {:>10} {:>11} {:>10} {:>9} {:>9}",
        "shard", "own ms", "own r/s", "decoder ms", "dec r/s", "reader ms", "rdr r/s", "dec/own", "rdr/own"
    );
    let mut json = Vec::new();
    for (name, file, cols, n) in shards {
        let path = dir.path().join(file);
        let bytes = std::fs::metadata(&path).unwrap().len();
        let own = RowReader::open(&path).unwrap();
        let mut dec = Decoder::open(&path, cols);
        let proj: Vec<usize> = {
            let r = FileReader::try_new(File::open(&path).unwrap(), None).unwrap();
            cols.iter().map(|c| r.schema().index_of(c).unwrap()).collect()
        };
        let mut fr = FileReader::try_new(File::open(&path).unwrap(), Some(proj)).unwrap();
        let mut rng = Lcg(42);
        let picks: Vec<u64> = (0..n).map(|_| (rng.next() as u64) % own.num_rows()).collect();

        let mut buf = Vec::new();
        let mut read_own = |row: u64, out: &mut Vec<Vec<u8>>| {
            for c in cols {
                let present = own.read_cell(row, c, &mut buf).unwrap();
                out.push(if present { buf.clone() } else { Vec::new() });
            }
        };
        let starts = dec.starts.clone();
        let mut read_fr = |row: u64, out: &mut Vec<Vec<u8>>| {
            let (b, r) = batch_of(&starts, row);
            fr.set_index(b).unwrap();
            let rb = fr.next().unwrap().unwrap();
            cells(&rb, r, out);
        };
        // The three agree, cell for cell.
        for &row in &picks[..4] {
            let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
            read_own(row, &mut a);
            dec.read(row, &mut b);
            read_fr(row, &mut c);
            assert!(a == b && b == c, "{name}: row {row} differs between readers");
        }
        let (mut t_own, mut t_dec, mut t_fr) = (Vec::new(), Vec::new(), Vec::new());
        let (mut r_dec, mut r_fr) = (Vec::new(), Vec::new());
        let mut out = Vec::new();
        for _ in 0..rounds {
            let mut time = |f: &mut dyn FnMut(u64, &mut Vec<Vec<u8>>)| {
                let t = Instant::now();
                for &row in &picks {
                    out.clear();
                    f(row, &mut out);
                }
                t.elapsed().as_secs_f64() * 1e3 / picks.len() as f64
            };
            let a = time(&mut read_own);
            let b = time(&mut |row, out| dec.read(row, out));
            let c = time(&mut read_fr);
            t_own.push(a);
            t_dec.push(b);
            t_fr.push(c);
            r_dec.push(b / a);
            r_fr.push(c / a);
        }
        let (a, b, c) = (median(t_own), median(t_dec), median(t_fr));
        let (rb, rc) = (median(r_dec), median(r_fr));
        println!(
            "{name:<26} {a:>11.4} {:>10.0} {b:>11.4} {:>10.0} {c:>11.4} {:>10.0} {rb:>9.1} {rc:>9.1}",
            1e3 / a,
            1e3 / b,
            1e3 / c
        );
        json.push(format!(
            "\"{file}\":{{\"bytes\":{bytes},\"rows_timed\":{n},\"own_ms\":{a:.5},\"decoder_ms\":{b:.5},\"file_reader_ms\":{c:.5},\"decoder_over_own\":{rb:.2},\"file_reader_over_own\":{rc:.2}}}"
        ));
    }
    println!(
        "{{\"rows_per_shard\":{rows},\"rounds\":{rounds},\"height\":{H},\"width\":{W},{}}}",
        json.join(",")
    );
}

/// (batch, row in batch) of a row, given the batches' cumulative starts.
fn batch_of(starts: &[u64], row: u64) -> (usize, usize) {
    let b = starts.partition_point(|&s| s <= row) - 1;
    (b, (row - starts[b]) as usize)
}
