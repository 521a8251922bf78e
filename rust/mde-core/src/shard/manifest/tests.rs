//! Manifests as each Python writer writes them parse; broken ones are refused with the file named.

use super::*;

fn parse(v: Value) -> Result<Manifest> {
    let p = Path::new("d/manifest.json");
    let m = Manifest::parse(&v.to_string(), p)?;
    m.validate(p)?;
    Ok(m)
}

#[test]
fn every_writer_parses() {
    // mde/kitti/prepare.py
    let prepared = serde_json::json!({
        "schema_version": 1, "mde_version": "0.1.0", "split": "train", "source_root": "/raw",
        "annotated_root": null, "split_lists": {"train": {"name": "eigen_zhou"}, "test": null},
        "options": {"size": [192, 640], "compression": "zstd"}, "depth_source": "velodyne_camera_z",
        "stored_size": [192, 640], "plan": {"rows": 5, "n_shards": 2, "keys_sha256": "ab"},
        "rows": 5, "complete": true, "null_depth_keys": [],
        "shards": [
            {"index": 0, "file": "part-00000.arrow", "rows": 3, "bytes": 10, "sha256": "00",
             "keys_sha256": "k", "first_key": "a", "null_depth_keys": []},
            {"index": 1, "file": "part-00001.arrow", "rows": 2, "bytes": 9, "sha256": "01",
             "keys_sha256": "k", "first_key": "b", "null_depth_keys": ["b"]}
        ]
    });
    let m = parse(prepared).unwrap();
    assert_eq!(m.stored_size, Some([192, 640]));
    assert_eq!(m.shards[1].null_depth_keys, vec!["b".to_string()]);
    assert!(m.extra.contains_key("split_lists") && !m.is_pseudo_labels());
    assert_eq!(
        m.shard_paths(Path::new("d")),
        vec![
            PathBuf::from("d/part-00000.arrow"),
            PathBuf::from("d/part-00001.arrow")
        ]
    );
    // mde/pseudo/label.py
    let pseudo = serde_json::json!({
        "schema_version": 1, "mde_version": "0.1.0", "split": "pseudo", "kind": "pseudo-labels",
        "generation": 2, "source_split": "unlabeled", "source_dir": "/d/unlabeled",
        "source_manifest_sha256": "s", "teacher": "/r/ck.pt", "checkpoint_sha256": "c",
        "teacher_generation": null, "config_hash": "h", "fingerprint": "f",
        "labeling": {"flip": true}, "depth_source": "pseudo", "depth_scale": 256,
        "stored_size": [192, 640], "options": {"compression": "zstd", "shard_rows": 64, "world_size": 1},
        "confidence": null, "plan": {"rows": 4, "n_shards": 1, "keys_sha256": "k"},
        "rows": 4, "complete": true, "null_depth_keys": [],
        "shards": [{"file": "pseudo-00000-of-00001-00000.arrow", "rank": 0, "part": 0, "rows": 4,
                    "bytes": 100, "sha256": "x", "keys_sha256": "k", "first_key": "a"}]
    });
    let m = parse(pseudo).unwrap();
    assert!(m.is_pseudo_labels() && m.generation == Some(2) && m.teacher_generation.is_none());
    // mde/data/synth.py, and the loader's own test fixtures
    for v in [
        serde_json::json!({"split": "synthetic", "rows": 3, "complete": true,
                           "shards": [{"index": 0, "file": "part-00000.arrow", "rows": 3, "bytes": 5, "sha256": "0"}]}),
        serde_json::json!({"rows": 3, "complete": true, "shards": [{"file": "p.arrow", "rows": 3}]}),
        serde_json::json!({"shards": [{"file": "s.arrow"}]}),
    ] {
        parse(v).unwrap();
    }
}

#[test]
fn broken_manifests_are_named() {
    let err = |v: Value| parse(v).unwrap_err().to_string();
    let p = Path::new("d/manifest.json");
    let e = Manifest::parse("{not json", p).unwrap_err().to_string();
    assert!(
        e.contains("d/manifest.json") && e.contains("corrupt manifest"),
        "{e}"
    );
    assert!(err(serde_json::json!({"rows": 1})).contains("no \"shards\" list"));
    assert!(err(serde_json::json!({"shards": [{"rows": 1}]})).contains("shard entry 0 has no \"file\""));
    assert!(err(serde_json::json!({"complete": false, "shards": []})).contains("incomplete"));
    assert!(err(serde_json::json!({"schema_version": 99, "shards": []})).contains("newer"));
    assert!(err(serde_json::json!({"shards": [{"file": "../x.arrow"}]})).contains("file name"));
    assert!(err(serde_json::json!({"shards": [{"file": "x.arrow.tmp-1"}]})).contains("file name"));
    assert!(err(serde_json::json!({"shards": [{"file": "/etc/passwd"}]})).contains("file name"));
    assert!(err(serde_json::json!({"shards": [{"file": "a\u{0}.arrow"}]})).contains("file name"));
    assert!(err(serde_json::json!({"shards": [{"file": "a.arrow"}, {"file": "a.arrow"}]})).contains("twice"));
    assert!(
        err(serde_json::json!({"rows": 5, "shards": [{"file": "a.arrow", "rows": 2}, {"file": "b.arrow", "rows": 2}]}))
            .contains("shards hold 4")
    );
    assert!(
        err(
            serde_json::json!({"complete": true, "rows": 2, "plan": {"rows": 2, "n_shards": 2},
                               "shards": [{"file": "a.arrow", "rows": 2}]})
        )
        .contains("plan has 2")
    );
    assert!(
        err(serde_json::json!({"shards": [{"file": "a.arrow", "rows": "many"}]}))
            .contains("corrupt manifest")
    );
    // A directory without a manifest is a missing input, not a shard error.
    let dir = crate::scratch::ScratchDir::new();
    assert!(matches!(
        Manifest::read(dir.path()),
        Err(CoreError::NotFound { .. })
    ));
}
