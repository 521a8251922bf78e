use mde_core::image::read_rgb8;
use mde_core::kitti::{StereoCalib, read_velodyne};
use mde_core::project::{DepthMode, project, to_u16};
use mde_core::resize::{ImageFilter, SparseResize, resize_rgb8, resize_sparse};
use std::path::Path;
use std::time::Instant;
fn main() {
    let date = std::env::args().nth(1).unwrap();
    let date = Path::new(&date);
    let calib = StereoCalib::load(date, 2).unwrap();
    let drive = date.join("2011_09_26_drive_0001_sync");
    let img_p = drive.join("image_02/data/0000000005.png");
    let velo_p = drive.join("velodyne_points/data/0000000005.bin");
    let n = 30;
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(std::fs::read(&img_p).unwrap());
    }
    println!(
        "read png bytes  {:.2} ms",
        t.elapsed().as_secs_f64() / n as f64 * 1e3
    );
    let t = Instant::now();
    let mut img = None;
    for _ in 0..n {
        img = Some(read_rgb8(&img_p).unwrap());
    }
    println!(
        "decode png      {:.2} ms",
        t.elapsed().as_secs_f64() / n as f64 * 1e3
    );
    let img = img.unwrap();
    let t = Instant::now();
    let mut pts = vec![];
    for _ in 0..n {
        pts = read_velodyne(&velo_p).unwrap();
    }
    println!(
        "read velodyne   {:.2} ms",
        t.elapsed().as_secs_f64() / n as f64 * 1e3
    );
    let t = Instant::now();
    let mut d = vec![];
    for _ in 0..n {
        d = to_u16(&project(&pts, &calib, DepthMode::CameraZ));
    }
    println!(
        "project+u16     {:.2} ms",
        t.elapsed().as_secs_f64() / n as f64 * 1e3
    );
    let t = Instant::now();
    let mut small = None;
    for _ in 0..n {
        small = Some(resize_rgb8(&img, 512, 256, ImageFilter::Bilinear).unwrap());
    }
    println!(
        "resize rgb      {:.2} ms",
        t.elapsed().as_secs_f64() / n as f64 * 1e3
    );
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(resize_sparse(&d, 1242, 375, 512, 256, SparseResize::Nearest).unwrap());
    }
    println!(
        "resize sparse   {:.2} ms",
        t.elapsed().as_secs_f64() / n as f64 * 1e3
    );
    for (name, data) in [
        ("native img", img.data.clone()),
        ("small img", small.unwrap().data),
    ] {
        for lvl in [1, 3] {
            let t = Instant::now();
            let mut len = 0;
            for _ in 0..n {
                len = zstd::bulk::compress(&data, lvl).unwrap().len();
            }
            println!(
                "zstd{lvl} {name:<10} {:.2} ms ({} -> {len})",
                t.elapsed().as_secs_f64() / n as f64 * 1e3,
                data.len()
            );
        }
        let t = Instant::now();
        let mut len = 0;
        for _ in 0..n {
            len = lz4_len(&data);
        }
        println!(
            "lz4 {name:<10} {:.2} ms ({len})",
            t.elapsed().as_secs_f64() / n as f64 * 1e3
        );
    }
}
fn lz4_len(d: &[u8]) -> usize {
    use std::io::Write;
    let mut e = lz4_flex::frame::FrameEncoder::new(Vec::new());
    e.write_all(d).unwrap();
    e.finish().unwrap().len()
}
