//! sago-gen and sago-import end to end: a tiny generated dataset, inspected, then one of its
//! containers corrupted (inspect must fail naming it), and the generated scene rendered by
//! sago-render from its own cameras.

use std::process::Command;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("sago-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn generate_inspect_corrupt_and_render() {
    let dir = tmp("gen");
    let out = Command::new(env!("CARGO_BIN_EXE_sago-gen"))
        .args([
            "--out",
            dir.to_str().unwrap(),
            "--train",
            "2",
            "--test",
            "1",
            "--views",
            "3",
            "--res",
            "32",
            "--points",
            "500",
            "--seed",
            "5",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "sago-gen: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(dir.join("dataset.json").is_file());
    let scenes: Vec<_> = std::fs::read_dir(dir.join("train"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(scenes.len(), 2, "{scenes:?}");

    let inspect = |p: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_sago-import"))
            .arg("inspect")
            .arg(p)
            .output()
            .unwrap()
    };
    let o = inspect(&dir);
    assert!(
        o.status.success(),
        "inspect of a fresh dataset: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );

    // sago-render reads the container's cameras.
    let renders = dir.join("renders");
    let ply = dir.join("g.ply");
    let g = sago_engine::raster::GaussiansHost {
        means: vec![[0.0, 0.0, 0.0]],
        log_scales: vec![[-1.0; 3]],
        quats: vec![[1.0, 0.0, 0.0, 0.0]],
        opacity_logits: vec![3.0],
        sh_degree: 0,
        sh: vec![1.0, 1.0, 1.0],
        channels: 0,
        features: vec![],
    };
    sago_tools::ply::write_ply(&ply, &g).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_sago-render"))
        .args([
            "--ply",
            ply.to_str().unwrap(),
            "--cameras",
            scenes[0].to_str().unwrap(),
            "--out",
            renders.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-render: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    for v in 0..3 {
        assert!(renders.join(format!("rgb_{v:04}.png")).is_file());
    }

    // Flip one byte in the middle of the file: inspect exits non-zero and names the file.
    let mut bytes = std::fs::read(&scenes[0]).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x5a;
    std::fs::write(&scenes[0], &bytes).unwrap();
    let o = inspect(&scenes[0]);
    assert!(!o.status.success(), "a corrupted container passed inspect");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let name = scenes[0]
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    assert!(text.contains(&name), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn objects_per_scene_option() {
    let dir = tmp("objects");
    let gen = |objects: &str| {
        Command::new(env!("CARGO_BIN_EXE_sago-gen"))
            .args([
                "--out",
                dir.to_str().unwrap(),
                "--train",
                "4",
                "--test",
                "0",
            ])
            .args([
                "--views",
                "1",
                "--res",
                "16",
                "--points",
                "10",
                "--overwrite",
            ])
            .args(["--objects", objects])
            .output()
            .unwrap()
    };
    let o = gen("2-3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for e in std::fs::read_dir(dir.join("train")).unwrap() {
        let p = e.unwrap().path();
        let n = sago_datasets::container::SceneFile::open(&p)
            .unwrap()
            .num_instances();
        assert!((2..=3).contains(&n), "{}: {n} objects", p.display());
    }
    let json = std::fs::read_to_string(dir.join("dataset.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["provenance"]["objects"], serde_json::json!([2, 3]));
    for bad in ["0-2", "3-2", "1-12", "x"] {
        let o = gen(bad);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("--objects"),
            "{bad}: {err}"
        );
    }
}
