//! Times the projection core on real scans:
//! `cargo run --release -p mde-core --example project_timing -- RAW/2011_09_26`.
use std::path::Path;
use std::time::Instant;

use mde_core::kitti::{StereoCalib, read_velodyne};
use mde_core::project::{DepthMode, project};

fn main() {
    let date = std::env::args().nth(1).expect("usage: project_timing RAW/<date>");
    let date = Path::new(&date);
    let calib = StereoCalib::load(date, 2).unwrap();
    let mut scans = Vec::new();
    for d in std::fs::read_dir(date).unwrap() {
        let v = d.unwrap().path().join("velodyne_points/data");
        if v.is_dir() {
            for f in std::fs::read_dir(v).unwrap() {
                scans.push(read_velodyne(&f.unwrap().path()).unwrap());
            }
        }
    }
    // Best of several rounds: the machine is shared, and the minimum is the least disturbed.
    let mut best = f64::INFINITY;
    let mut hits = 0usize;
    for _ in 0..20 {
        let t = Instant::now();
        for s in &scans {
            let d = project(s, &calib, DepthMode::CameraZ);
            hits += (d[d.len() / 2] > 0.0) as usize;
        }
        best = best.min(t.elapsed().as_secs_f64() / scans.len() as f64);
    }
    println!(
        "{} scans, best round {:.3} ms per projection ({hits})",
        scans.len(),
        best * 1e3
    );
}
