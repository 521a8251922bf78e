//! Times `prepare_frames` on the real sample frames with 1 and 2 threads:
//! `cargo run --release -p mde-core --example prepare_timing -- RAW`.
use std::path::PathBuf;
use std::time::Instant;

use mde_core::kitti::FrameRef;
use mde_core::prepare::{DepthSource, PrepareOptions, load_calibs, prepare_frames};
use mde_core::project::DepthMode;
use mde_core::resize::{ImageFilter, SparseResize};

fn main() {
    let raw = PathBuf::from(std::env::args().nth(1).expect("usage: prepare_timing RAW"));
    let date = raw.join("2011_09_26");
    let mut frames = Vec::new();
    for d in std::fs::read_dir(&date).unwrap() {
        let d = d.unwrap().path();
        let v = d.join("velodyne_points/data");
        if !v.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(v).unwrap() {
            let stem = f
                .unwrap()
                .path()
                .file_stem()
                .unwrap()
                .to_string_lossy()
                .to_string();
            for side in ["l", "r"] {
                let line = format!(
                    "2011_09_26/{} {stem} {side}",
                    d.file_name().unwrap().to_string_lossy()
                );
                frames.push(FrameRef::parse_line(&line).unwrap());
            }
        }
    }
    let calibs = load_calibs(&raw, &frames).unwrap();
    for (name, size) in [("256x512", Some((256, 512))), ("native", None)] {
        let o = PrepareOptions {
            raw_root: raw.clone(),
            annotated_root: None,
            depth: DepthSource::Velodyne(DepthMode::CameraZ),
            size,
            image_filter: ImageFilter::Bilinear,
            depth_resize: SparseResize::Nearest,
            missing_depth_is_null: false,
        };
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let t = Instant::now();
                let s = prepare_frames(&frames, &calibs, &o, &pool).unwrap();
                best = best.min(t.elapsed().as_secs_f64());
                assert_eq!(s.len(), frames.len());
            }
            println!(
                "{name:<8} {threads} thread(s): {:.2} ms per image",
                best * 1e3 / frames.len() as f64
            );
        }
    }
}
