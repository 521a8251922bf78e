//! Per-map cost of writing and reading pseudo-label shards (zstd, per-cell frames): encode
//! (quantise + planar residuals + zstd, maps in parallel), write + finish, read + decode.
//! Maps: a synthetic 256×512 ground plane with 80 m sky, or `MAPS=file` holding N·256·512
//! little-endian f32 metres (e.g. the benchmark's maps). The codec uses every core the process may
//! run on: `taskset -c 0` measures one.
//!
//!     cargo run --release -p mde-core --example pseudo_timing
use std::collections::HashMap;
use std::time::Instant;

use mde_core::pseudo::{PseudoWriter, read_pseudo};
use mde_core::shard::Compression;
use mde_core::shard::codec::{Maps, encode_cells};

fn best(f: &mut dyn FnMut()) -> f64 {
    (0..5)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let (h, w) = (256usize, 512usize);
    let maps: Vec<f32> = match std::env::var("MAPS") {
        Ok(f) => std::fs::read(f)
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Err(_) => (0..32 * h * w)
            .map(|i| {
                let (k, y, x) = (i / (h * w), (i / w % h) as f32, (i % w) as f32);
                if y < 100.0 {
                    80.0
                } else {
                    (1188.0 / (y - 99.0)).min(80.0) + 0.001 * x + 0.01 * k as f32
                }
            })
            .collect(),
    };
    let n = maps.len() / (h * w);
    let keys: Vec<String> = (0..n).map(|i| format!("k{i}")).collect();
    let dir = mde_core::scratch::ScratchDir::new();
    let p = dir.path().join("p.arrow");
    let enc = PseudoWriter::create(&p, h, w, Compression::Zstd, HashMap::new())
        .unwrap()
        .encoding();
    let mut cells = Vec::new();
    let t_enc = best(&mut || cells = encode_cells(Maps::Metres(&maps), w, h * w, enc).unwrap());
    let t_write = best(&mut || {
        let mut wr = PseudoWriter::create(&p, h, w, Compression::Zstd, HashMap::new()).unwrap();
        wr.write_cells(&keys, &cells, None).unwrap();
        wr.finish().unwrap();
    });
    let t_read = best(&mut || assert_eq!(read_pseudo(&p).unwrap().len(), n));
    let bytes = std::fs::metadata(&p).unwrap().len() as f64 / n as f64;
    let ms = |t: f64| 1e3 * t / n as f64;
    println!(
        "{n} maps, {} cores: encode {:.3} ms/map, write+finish {:.3} ms/map, read+decode {:.3} ms/map, {:.1} KiB/map",
        std::thread::available_parallelism().map_or(1, |t| t.get()),
        ms(t_enc),
        ms(t_write),
        ms(t_read),
        bytes / 1024.0
    );
}
