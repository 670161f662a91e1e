//! `sago-gold train` at CI size: a tiny configuration on a tiny generated dataset (2
//! training scenes × 4 views of 32×32, 1 validation scene), a few dozen steps. Checks that
//! the loss decreases, that every output is written, that `--resume` continues the run
//! (step count, history and schedule position), and that the best model labels scenes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use sago_datasets::synth::{write_dataset, DatasetSpec, SynthConfig};

/// Mean loss of the last 8 steps over the mean of the first 8, after 36 steps. Measured
/// 0.48 on lavapipe (196.1 → 94.8); the threshold leaves room for other devices.
const LOSS_RATIO_MAX: f64 = 0.8;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sago-gold-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(args: &[&str]) -> Output {
    let o = Command::new(env!("CARGO_BIN_EXE_sago-gold"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-gold {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn losses(out: &Path) -> Vec<f64> {
    let h: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("history.json")).unwrap()).unwrap();
    h["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["loss"].as_f64().unwrap())
        .collect()
}

#[test]
fn train_decreases_loss_and_resumes() {
    let dir = tmp("ci");
    let data = dir.join("ds");
    let spec = DatasetSpec {
        seed: 5,
        train: 2,
        test: 1,
        scene: SynthConfig {
            views: 4,
            width: 32,
            height: 32,
            supersample: 1,
            points: 200,
            threads: 1,
            ..SynthConfig::default()
        },
    };
    write_dataset(&data, &spec, |_, _| {}).unwrap();
    let cfg = serde_json::json!({
        "image_size": 32, "num_slots": 3, "int_size": 5, "ext_size": 3, "bck_size": 2,
        "mlp_hidden": 9, "cnn_hidden": 4, "feat": 48, "decoder_hidden": [16, 16],
        "num_iterations": 2, "num_cls": sago_datasets::synth::class_names().len(),
    });
    let cfg_path = dir.join("config.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let opts = serde_json::json!({
        "batch": 2, "lr_encoder": 2e-3, "lr_decoder": 5e-3, "warmup": 0.05, "pool": 8,
        "val_views": 2, "seed": 3,
    });
    let opts_path = dir.join("options.json");
    std::fs::write(&opts_path, opts.to_string()).unwrap();
    let out = dir.join("run");
    let (train, test) = (data.join("train"), data.join("test"));
    let base = [
        "train",
        "--data",
        s(&train),
        "--val",
        s(&test),
        "--out",
        s(&out),
        "--config",
        s(&cfg_path),
        "--options",
        s(&opts_path),
        "--json",
    ];
    let mut args = base.to_vec();
    args.extend(["--steps", "36"]);
    let o = run(&args);
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("{summary}");
    assert_eq!(summary["steps"], 36);
    for f in [
        "last.safetensors",
        "best.safetensors",
        "history.json",
        "curves.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let l = losses(&out);
    assert_eq!(l.len(), 36);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&l[..8]), mean(&l[l.len() - 8..]));
    eprintln!(
        "loss: first 8 steps {first:.3}, last 8 {last:.3}, ratio {:.3}",
        last / first
    );
    assert!(
        last <= LOSS_RATIO_MAX * first,
        "loss did not decrease: {first:.3} → {last:.3}"
    );
    // Resume to 44 steps: the history continues where it stopped (configuration and
    // options come from the checkpoint).
    let mut args = base[..7].to_vec();
    args.extend(["--json", "--steps", "44", "--resume"]);
    let o = run(&args);
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["steps"], 44);
    let l2 = losses(&out);
    assert_eq!(l2.len(), 44);
    assert_eq!(&l2[..36], &l[..], "resume rewrote the history");
    let val = summary["val"].as_array().unwrap();
    assert!(val.len() >= 10, "one validation per epoch: {}", val.len());
    for v in val {
        let ari = v["fg_ari"].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&ari));
    }
    // Resuming under other options keeps the batch: another batch is refused by name.
    let other = dir.join("other_batch.json");
    std::fs::write(&other, r#"{"batch": 7}"#).unwrap();
    let mut args = base[..7].to_vec();
    args.extend(["--steps", "48", "--resume", "--options", s(&other)]);
    let o = Command::new(env!("CARGO_BIN_EXE_sago-gold"))
        .args(&args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("keeps its batch"),
        "{err}"
    );
    // Resuming without a checkpoint is an error naming the file.
    let empty = dir.join("empty");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-gold"))
        .args([
            "train",
            "--data",
            s(&train),
            "--val",
            s(&test),
            "--out",
            s(&empty),
            "--resume",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("last.safetensors"), "{err}");
    // The best model labels a scene.
    run(&[
        "label",
        "--model",
        s(&out.join("best.safetensors")),
        "--data",
        s(&test),
    ]);
    let _ = std::fs::remove_dir_all(&dir);
}
