//! Batches per second of the Rust loader alone (no Python), to tell its own cost from the
//! binding's. Data: a split directory, e.g. one written by `tools/bench_loader.py --keep DIR`
//! (then `DIR/shards`).
//!
//! ```text
//! cargo run --release -p mde-core --example loader_timing -- DIR/shards [threads] [epochs] [preset]
//! ```
//! For one core, run it under `taskset -c 0`.
use mde_core::augment::AugmentConfig;
use mde_core::loader::{Loader, LoaderOptions, SourceSpec};
use std::path::PathBuf;
use std::time::Instant;

fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap();
    let f: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) / 100.0
}

fn main() {
    let mut a = std::env::args().skip(1);
    let dir = PathBuf::from(
        a.next()
            .expect("usage: loader_timing SPLIT_DIR [threads] [epochs] [preset]"),
    );
    let threads: usize = a.next().map_or(1, |s| s.parse().unwrap());
    let epochs: u64 = a.next().map_or(3, |s| s.parse().unwrap());
    let preset = a.next().unwrap_or_else(|| "student".into());
    let opts = LoaderOptions {
        threads,
        prefetch: 4,
        augment: AugmentConfig::preset(&preset).expect("preset"),
        ..Default::default()
    };
    let spec = SourceSpec {
        path: dir,
        depth_from: None,
        weight: 1.0,
    };
    let loader = Loader::new(&[spec], opts).unwrap();
    let run = |epoch: u64| {
        let mut n = 0;
        let mut it = loader.iter(epoch, 0).unwrap();
        while let Some(b) = it.next_blocking() {
            let b = b.unwrap();
            n += b.len;
            loader.recycle(b);
        }
        n
    };
    run(0); // warm-up: page cache, pool, allocator
    let (t, c) = (Instant::now(), cpu_s());
    let n: usize = (1..=epochs).map(run).sum();
    let (dt, dc) = (t.elapsed().as_secs_f64(), cpu_s() - c);
    println!(
        "{n} samples, {threads} thread(s), {preset}: {:.1} samples/s, {:.3} ms wall and {:.3} ms CPU per sample",
        n as f64 / dt,
        dt / n as f64 * 1e3,
        dc / n as f64 * 1e3
    );
}
