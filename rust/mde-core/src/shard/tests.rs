//! Writing and reading prepared shards: codecs, atomicity, the background writer, truncation.

use std::collections::HashMap;

use arrow_schema::{DataType, Field, Schema};

use super::*;

fn sample(i: i32, depth: Option<Vec<u16>>) -> Sample {
    Sample {
        key: format!("2011_09_26/d {i:010} l"),
        drive: "2011_09_26/d".into(),
        frame: i,
        side: "l".into(),
        height: 2,
        width: 3,
        native_height: 4,
        native_width: 6,
        fx: 1.0,
        fy: 2.0,
        cx: 3.0,
        cy: 4.0,
        image: vec![i as u8; 18],
        depth,
    }
}

#[test]
fn roundtrip_all_codecs_and_atomicity() {
    let dir = crate::scratch::ScratchDir::new();
    for c in [Compression::None, Compression::Lz4, Compression::Zstd] {
        let p = dir.path().join(format!("{c:?}.arrow"));
        let rows = vec![sample(1, Some(vec![1, 2, 3, 4, 5, 65535])), sample(2, None)];
        let md = HashMap::from([("mde".to_string(), "{\"split\":\"test\"}".to_string())]);
        let mut w = ShardWriter::create(&p, sample_schema(true, md), c).unwrap();
        w.write_samples(&rows).unwrap();
        assert!(!p.exists(), "final name must not exist before finish");
        assert_eq!(w.finish().unwrap(), 2);
        assert_eq!(read_samples(&p).unwrap(), rows);
        assert_eq!(read_metadata(&p).unwrap()["mde"], "{\"split\":\"test\"}");
    }
    // An abandoned writer leaves nothing behind.
    let p = dir.path().join("abandoned.arrow");
    {
        let mut w = ShardWriter::create(&p, sample_schema(false, HashMap::new()), Compression::Zstd).unwrap();
        w.write_samples(&[sample(3, None)]).unwrap();
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
}

#[test]
fn background_writer_matches_and_cleans_up() {
    let dir = crate::scratch::ScratchDir::new();
    let rows: Vec<Sample> = (0..7).map(|i| sample(i, Some(vec![i as u16; 6]))).collect();
    let direct = dir.path().join("direct.arrow");
    let mut w = ShardWriter::create_with_level(
        &direct,
        sample_schema(true, HashMap::new()),
        Compression::Zstd,
        Some(1),
    )
    .unwrap();
    for ch in rows.chunks(3) {
        w.write_samples(ch).unwrap();
    }
    w.finish().unwrap();
    let bg = dir.path().join("bg.arrow");
    let mut b = BackgroundWriter::spawn(
        SampleBatcher::new(
            ShardWriter::create_with_level(
                &bg,
                sample_schema(true, HashMap::new()),
                Compression::Zstd,
                Some(1),
            )
            .unwrap(),
            3,
        ),
        "test-writer",
        1,
    )
    .unwrap();
    // Handed over in other groupings, stored as the same batches of 3 (3 + 3 + 1).
    for ch in [&rows[..1], &rows[1..5], &rows[5..5], &rows[5..]] {
        b.write(ch.to_vec()).unwrap();
    }
    assert_eq!(b.rows(), 7);
    assert!(!bg.exists());
    assert_eq!(b.finish().unwrap(), 7);
    assert_eq!(std::fs::read(&bg).unwrap(), std::fs::read(&direct).unwrap());
    // A level only means something for zstd; out-of-range levels are refused up front.
    let lz = ShardWriter::create_with_level(
        &dir.path().join("x.arrow"),
        sample_schema(true, HashMap::new()),
        Compression::Lz4,
        Some(1),
    );
    assert!(lz.err().unwrap().to_string().contains("zstd only"));
    assert!(
        ShardWriter::create_with_level(
            &dir.path().join("y.arrow"),
            sample_schema(true, HashMap::new()),
            Compression::Zstd,
            Some(99)
        )
        .is_err()
    );
    // A write error (batch that does not fit the schema) surfaces, and nothing is left behind.
    let bad = dir.path().join("bad.arrow");
    let wrong = Schema::new(vec![Field::new("key", DataType::Int32, false)]);
    let sink = SampleBatcher::new(ShardWriter::create(&bad, wrong, Compression::None).unwrap(), 1);
    let mut b = BackgroundWriter::spawn(sink, "test-writer", 1).unwrap();
    let mut first = Ok(());
    for _ in 0..3 {
        first = first.and(b.write(vec![sample(1, Some(vec![1; 6]))]));
    }
    let e = first
        .and_then(|_| b.finish().map(|_| ()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("building batch"), "{e}");
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left.len(), 2, "{left:?}");
    // Aborted or dropped with rows still queued: nothing is left behind either.
    for abort in [true, false] {
        let p = dir.path().join(format!("abandoned-{abort}.arrow"));
        let w = ShardWriter::create(&p, sample_schema(true, HashMap::new()), Compression::None).unwrap();
        let mut b = BackgroundWriter::spawn(SampleBatcher::new(w, 2), "test-writer", 1).unwrap();
        for r in &rows {
            b.write(vec![r.clone()]).unwrap();
        }
        if abort {
            b.abort();
        }
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}

#[test]
fn truncation_is_detected() {
    let dir = crate::scratch::ScratchDir::new();
    let p = dir.path().join("t.arrow");
    let mut w = ShardWriter::create(&p, sample_schema(true, HashMap::new()), Compression::None).unwrap();
    w.write_samples(&[sample(1, Some(vec![7; 6]))]).unwrap();
    w.finish().unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 20]).unwrap();
    let e = verify(&p).unwrap_err().to_string();
    assert!(e.contains("t.arrow"), "{e}");
}
