//! The codecs against literal reference implementations, and their error cases.

use super::*;

#[test]
fn empty_maps_decode_to_empty() {
    for enc in [
        DepthEncoding::Raw,
        DepthEncoding::VDelta,
        DepthEncoding::DxDyZigzag,
    ] {
        for (h, w) in [(0, 0), (3, 0), (0, 5)] {
            let mut out = vec![7u16; 4];
            enc.decode(&[], h, w, &mut out, &mut Vec::new()).unwrap();
            assert!(out.is_empty(), "{enc:?} {h}x{w}");
        }
    }
}

#[test]
fn quantisation() {
    assert_eq!(quantize_depth(0.0), 0);
    assert_eq!(quantize_depth(-1.0), 0);
    assert_eq!(quantize_depth(f32::NAN), 0);
    assert_eq!(quantize_depth(f32::INFINITY), 0);
    assert_eq!(quantize_depth(1e-6), 1);
    assert_eq!(quantize_depth(1.0), 256);
    assert_eq!(quantize_depth(1000.0), 65535);
    for d in [0.01f32, 3.3, 12.345, 79.99] {
        assert!((quantize_depth(d) as f32 / 256.0 - d).abs() <= 1.0 / 512.0 + 1e-6);
    }
    assert_eq!(quantize_confidence(0.5), 128);
    assert_eq!(quantize_confidence(2.0), 255);
}

#[test]
fn quantisation_matches_f64_rounding() {
    // The reference: floor(d·256 + 0.5) in f64, clamped (numpy's form in pseudo_io.py).
    use rand_core::Rng;
    let mut st = crate::rng::sample_rng(3, 0, 0);
    for i in 0..300_000u32 {
        let d = match i % 3 {
            0 => crate::rng::unit(&mut st) as f32 * 300.0,
            1 => (i / 3) as f32 / 512.0, // every half-unit tie up to ~195 m
            _ => f32::from_bits(st.next_u32()),
        };
        let want = if d.is_finite() && d > 0.0 {
            ((d as f64 * 256.0 + 0.5).floor()).clamp(1.0, 65535.0) as u16
        } else {
            0
        };
        assert_eq!(quantize_depth(d), want, "{d}");
    }
}

/// The planar residual written out literally (i32 arithmetic, then reduced), independent of
/// the row-wise encoder.
fn dxdy_reference(q: &[u16], h: usize, w: usize) -> Vec<u8> {
    let at = |i: isize, j: isize| -> i32 {
        if i < 0 || j < 0 {
            0
        } else {
            q[i as usize * w + j as usize] as i32
        }
    };
    let mut out = vec![0u8; 2 * h * w];
    for i in 0..h as isize {
        for j in 0..w as isize {
            let r = (at(i, j) - at(i - 1, j) - at(i, j - 1) + at(i - 1, j - 1)).rem_euclid(65536);
            let r = r as u16 as i16 as i32; // the residual as a signed 16-bit value
            let z = if r >= 0 { 2 * r } else { -2 * r - 1 } as u16;
            let k = i as usize * w + j as usize;
            (out[k], out[h * w + k]) = (z as u8, (z >> 8) as u8);
        }
    }
    out
}

fn test_map(h: usize, w: usize) -> Vec<u16> {
    (0..h * w)
        .map(|i| ((i * 7919) % 65536) as u16 ^ (i as u16).rotate_left(5))
        .collect()
}

#[test]
fn dxdy_zigzag_matches_reference_and_roundtrips() {
    for (h, w) in [(1, 1), (1, 7), (5, 1), (4, 6), (256, 512)] {
        let mut maps = vec![test_map(h, w), vec![0; h * w], vec![65535; h * w]];
        maps.push(
            (0..h * w)
                .map(|i| (1000 + i % w * 3 + i / w * 5) as u16)
                .collect(),
        ); // a plane
        for q in maps {
            let mut enc = vec![0u8; 2 * h * w];
            encode_dxdy_planes(&q, w, &mut enc);
            assert_eq!(enc, dxdy_reference(&q, h, w), "{h}x{w}");
            let mut back = vec![9; 3];
            DepthEncoding::DxDyZigzag
                .decode(&enc, h, w, &mut back, &mut Vec::new())
                .unwrap();
            assert_eq!(back, q);
            assert!(
                DepthEncoding::DxDyZigzag
                    .decode(&enc[1..], h, w, &mut back, &mut Vec::new())
                    .is_err()
            );
            // The same planes as one zstd frame.
            let z = zstd::bulk::compress(&enc, PSEUDO_ZSTD_LEVEL).unwrap();
            let mut scratch = Vec::new();
            DepthEncoding::DxDyZigzagZstd
                .decode(&z, h, w, &mut back, &mut scratch)
                .unwrap();
            assert_eq!(back, q);
            let short = zstd::bulk::compress(&enc[1..], PSEUDO_ZSTD_LEVEL).unwrap();
            assert!(
                DepthEncoding::DxDyZigzagZstd
                    .decode(&short, h, w, &mut back, &mut scratch)
                    .is_err()
            );
            assert!(
                DepthEncoding::DxDyZigzagZstd
                    .decode(&z[..z.len() / 2], h, w, &mut back, &mut scratch)
                    .is_err()
            );
        }
    }
    // A plane has zero residuals past the first row and column.
    let mut enc = vec![0u8; 8];
    encode_dxdy_planes(&[10, 13, 15, 18], 2, &mut enc);
    // r = [10, 3, 5, 0] → zigzag [20, 6, 10, 0]; high bytes 0.
    assert_eq!(enc, vec![20, 6, 10, 0, 0, 0, 0, 0]);
    encode_dxdy_planes(&[10, 9, 10, 9], 2, &mut enc); // r = [10, −1, 0, 0] → [20, 1, 0, 0]
    assert_eq!(enc, vec![20, 1, 0, 0, 0, 0, 0, 0]);
}

#[test]
fn fused_quantize_encode_equals_two_steps() {
    let (h, w) = (37, 53);
    let mut st = crate::rng::sample_rng(5, 0, 0);
    let d: Vec<f32> = (0..h * w)
        .map(|i| match i % 7 {
            0 => 0.0,
            1 => f32::NAN,
            _ => crate::rng::unit(&mut st) as f32 * 90.0,
        })
        .collect();
    let q: Vec<u16> = d.iter().map(|&x| quantize_depth(x)).collect();
    let mut two = vec![0u8; 2 * h * w];
    encode_dxdy_planes(&q, w, &mut two);
    let mut fused = vec![0u8; 2 * h * w];
    quantize_encode(&d, w, &mut fused);
    assert_eq!(fused, two);
    // encode_cells: metres and units give the same cells, zstd ones decode to them.
    let plain = DepthEncoding::DxDyZigzag;
    assert_eq!(
        encode_cells(Maps::Metres(&d), w, h * w, plain).unwrap(),
        vec![two.clone()]
    );
    assert_eq!(
        encode_cells(Maps::Units(&q), w, h * w, plain).unwrap(),
        vec![two.clone()]
    );
    let z = encode_cells(Maps::Metres(&d), w, h * w, DepthEncoding::DxDyZigzagZstd).unwrap();
    let mut planes = Vec::new();
    unzstd(&z[0], 2 * h * w, &mut planes).unwrap();
    assert_eq!(planes, two);
    assert!(encode_cells(Maps::Units(&q[1..]), w, h * w, plain).is_err());
    assert!(encode_cells(Maps::Units(&q), w, h * w, DepthEncoding::Raw).is_err());
}

#[test]
fn older_encodings_still_decode() {
    let (h, w) = (4, 6);
    let q = test_map(h, w);
    let raw: Vec<u8> = q.iter().flat_map(|v| v.to_le_bytes()).collect();
    // vdelta_byteplanes: row minus the row above, low bytes then high bytes.
    let mut vd = vec![0u8; 2 * h * w];
    for k in 0..h * w {
        let d = q[k].wrapping_sub(if k >= w { q[k - w] } else { 0 });
        (vd[k], vd[h * w + k]) = (d as u8, (d >> 8) as u8);
    }
    for (enc, cell) in [(DepthEncoding::Raw, &raw), (DepthEncoding::VDelta, &vd)] {
        let mut back = Vec::new();
        enc.decode(cell, h, w, &mut back, &mut Vec::new()).unwrap();
        assert_eq!(back, q, "{enc:?}");
        assert_eq!(DepthEncoding::from_metadata(Some(enc.name())), Ok(enc));
    }
    assert_eq!(DepthEncoding::from_metadata(None), Ok(DepthEncoding::Raw));
    assert!(
        DepthEncoding::from_metadata(Some("zfp"))
            .unwrap_err()
            .contains("newer mde")
    );
}
