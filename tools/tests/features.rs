//! `sago-gold features` and training on the cached features (backbone `cached`), at CI
//! size: random full-size DINOv2 ViT-S/14 weights (the layout the fetched file has) run at
//! 28 px (a 2×2 grid), two blocks, on a tiny generated dataset. Checks the section written
//! into every scene, that a second run leaves the scenes alone, that training reads the
//! features (and names the scene and the fix when they are missing or do not fit), and that
//! the trained model labels scenes without any backbone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use sago_datasets::synth::{write_dataset, DatasetSpec, SynthConfig};
use sago_datasets::SceneFile;
use sago_engine::gold::vit::VitConfig;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sago-features-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn gold(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sago-gold"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> Output {
    let o = gold(args);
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

/// Random weights for every tensor of the ViT-S/14 (`sago_tools::gold::random_vit`: the
/// layout of the fetched file), written as safetensors.
fn random_dinov2(path: &Path) {
    let w = sago_tools::gold::random_vit(&VitConfig::dinov2_vits14(224, 0), 4).unwrap();
    // Marked as the pinned file's conversion, so that it can also stand in for the fetched
    // backbone under a test's own cache folder.
    let pinned = sago_tools::backbone::pinned("dinov2-vits14").unwrap();
    let meta = BTreeMap::from([(
        "source_sha256".to_string(),
        pinned.member_sha256.to_string(),
    )]);
    let bytes = sago_engine::gold::safetensors::serialize(&w.tensors, &meta);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn features_are_cached_once_and_train_a_cached_model() {
    let dir = tmp("ci");
    let data = dir.join("ds");
    let spec = DatasetSpec {
        seed: 8,
        train: 2,
        test: 1,
        scene: SynthConfig {
            views: 3,
            width: 32,
            height: 32,
            supersample: 1,
            points: 100,
            threads: 1,
            ..SynthConfig::default()
        },
    };
    write_dataset(&data, &spec, |_, _| {}).unwrap();
    let weights = dir.join("dinov2.safetensors");
    random_dinov2(&weights);
    let (train, test) = (data.join("train"), data.join("test"));

    // Training a cached model before the features exist names the scene and the command.
    let cfg = serde_json::json!({
        "backbone": "cached", "image_size": 24, "num_slots": 3, "int_size": 5, "ext_size": 3,
        "bck_size": 2, "mlp_hidden": 9, "cnn_hidden": 4, "feat": 384, "decoder_hidden": [16],
        "num_iterations": 2, "rel_pos": true, "num_cls": sago_datasets::synth::class_names().len(),
    });
    let cfg_path = dir.join("config.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let out = dir.join("run");
    let train_args = |steps: &'static str| {
        vec![
            "train".to_string(),
            "--data".into(),
            s(&train).into(),
            "--val".into(),
            s(&test).into(),
            "--out".into(),
            s(&out).into(),
            "--config".into(),
            s(&cfg_path).into(),
            "--steps".into(),
            steps.into(),
            "--batch".into(),
            "2".into(),
            "--json".into(),
        ]
    };
    let args = train_args("2");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = gold(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("no cached features") && err.contains("sago-gold features"),
        "{err}"
    );

    let feat_args = [
        "features",
        "--data",
        s(&data),
        "--weights",
        s(&weights),
        "--image-size",
        "28",
        "--layer",
        "2",
        "--json",
    ];
    let o = ok(&feat_args);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["scenes_written"], 3, "{j}");
    assert_eq!(j["views"], 9, "{j}");
    assert_eq!(j["grid"], 2, "{j}");
    let first = std::fs::read(train.join("train_00000.sago")).unwrap();
    let f = SceneFile::open(train.join("train_00000.sago")).unwrap();
    let x = f.features().expect("features section");
    assert_eq!((x.grid_h, x.grid_w, x.channels), (2, 2, 384));
    assert!(
        x.backbone
            .starts_with("dinov2-vits14 layer 2 28px weights "),
        "{}",
        x.backbone
    );
    let v0: Vec<f32> = f
        .features_view(0)
        .unwrap()
        .iter()
        .map(|&b| half::f16::from_bits(b).to_f32())
        .collect();
    assert!(v0.iter().all(|v| v.is_finite()) && v0.iter().any(|&v| v != 0.0));
    drop(f);
    // Again: nothing to do, the files untouched.
    let o = ok(&feat_args);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (j["scenes_written"].clone(), j["scenes_unchanged"].clone()),
        (0.into(), 3.into())
    );
    assert_eq!(
        std::fs::read(train.join("train_00000.sago")).unwrap(),
        first
    );

    // A model whose grid or width does not fit the features is refused with both sizes.
    let bad = serde_json::json!({"backbone": "cached", "image_size": 24, "num_slots": 3,
        "int_size": 5, "ext_size": 3, "bck_size": 2, "mlp_hidden": 9, "cnn_hidden": 4,
        "feat": 48, "decoder_hidden": [16], "rel_pos": true, "num_cls": 12});
    let bad_path = dir.join("bad.json");
    std::fs::write(&bad_path, bad.to_string()).unwrap();
    let mut args = train_args("2");
    args[8] = s(&bad_path).into();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = gold(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("are 2x2x384, the model needs 2x2x48"),
        "{err}"
    );

    let args = train_args("4");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = ok(&args);
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["steps"], 4, "{summary}");
    assert!(
        summary["last_loss"].as_f64().unwrap().is_finite(),
        "{summary}"
    );
    // With `target_norm` the run keeps the training split's per-channel statistics in its
    // checkpoint: one mean and one positive std per channel, over the 2 training scenes'
    // 3 views × 2² tokens.
    let opts = dir.join("norm.json");
    std::fs::write(&opts, r#"{"target_norm": true, "batch": 2}"#).unwrap();
    let norm_out = dir.join("norm_run");
    let norm_args = [
        "train",
        "--data",
        s(&train),
        "--val",
        s(&test),
        "--out",
        s(&norm_out),
        "--config",
        s(&cfg_path),
        "--options",
        s(&opts),
        "--steps",
        "2",
        "--json",
    ];
    ok(&norm_args);
    let (_, meta) =
        sago_engine::gold::safetensors::read(&norm_out.join("last.safetensors")).unwrap();
    let state: serde_json::Value =
        serde_json::from_str(&meta[sago_tools::gold_train::STATE_KEY]).unwrap();
    let st = &state["target_stats"];
    assert_eq!(st["tokens"], 24, "{st}");
    assert_eq!(st["mean"].as_array().unwrap().len(), 384);
    assert!(st["std"]
        .as_array()
        .unwrap()
        .iter()
        .all(|v| v.as_f64().unwrap() > 0.0));
    // The cells' mean target's loss per view: positive (random views differ), and at most
    // the standardised target's whole energy, 4 tokens × 384 unit-variance channels.
    let cm = st["cell_mean_rec"].as_f64().unwrap();
    assert!(cm > 0.0 && cm <= 4.0 * 384.0 + 1e-6, "{st}");
    // Every step's reconstruction is reported against it.
    let hist: serde_json::Value =
        serde_json::from_slice(&std::fs::read(norm_out.join("history.json")).unwrap()).unwrap();
    let steps = hist["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2, "{hist}");
    for r in steps {
        let want = r["rec"].as_f64().unwrap() / cm;
        let got = r["rec_vs_cell_mean"].as_f64().unwrap();
        assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{r}");
    }

    // `target_pca` projects the standardised features onto their leading axes: the model's
    // `feat` must be their number, and the checkpoint keeps the axes.
    let pca_cfg = serde_json::json!({"backbone": "cached", "image_size": 24, "num_slots": 3,
        "int_size": 5, "ext_size": 3, "bck_size": 2, "mlp_hidden": 9, "cnn_hidden": 4,
        "feat": 8, "decoder_hidden": [16], "rel_pos": true, "num_cls": 12});
    let pca_cfg_path = dir.join("pca.json");
    std::fs::write(&pca_cfg_path, pca_cfg.to_string()).unwrap();
    let pca_run = |pca: u32, out: &str| {
        let opts = dir.join(format!("{out}.json"));
        std::fs::write(&opts, format!(r#"{{"target_pca": {pca}, "batch": 2}}"#)).unwrap();
        let mut a = norm_args.map(String::from);
        a[6] = s(&dir.join(out)).into();
        a[8] = s(&pca_cfg_path).into();
        a[10] = s(&opts).into();
        gold(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let o = pca_run(6, "pca6");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("`target_pca` 6 needs the model's `feat` to be 6"),
        "{err}"
    );
    let o = pca_run(8, "pca8");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, meta) =
        sago_engine::gold::safetensors::read(&dir.join("pca8").join("last.safetensors")).unwrap();
    let state: serde_json::Value =
        serde_json::from_str(&meta[sago_tools::gold_train::STATE_KEY]).unwrap();
    let st = &state["target_stats"];
    assert_eq!(st["components"].as_array().unwrap().len(), 8 * 384);
    let explained = st["explained"].as_f64().unwrap();
    // 24 tokens span at most 23 dimensions of the standardised features, so 8 axes carry
    // a real share but not all of it.
    assert!(explained > 0.3 && explained < 1.0, "{explained}");

    // The model labels scenes with no backbone at all.
    let o = ok(&[
        "label",
        "--model",
        s(&out.join("best.safetensors")),
        "--data",
        s(&test),
        "--json",
    ]);
    let _ = o;
    let f = SceneFile::open(test.join("test_00000.sago")).unwrap();
    assert!(f
        .supervision()
        .is_some_and(|x| x.producer.starts_with("gold-cached-")));
    drop(f);

    // slot_input `features` (no CNN) with the cell colour appended: `feat` is the 8 axes
    // + 3 colour channels; 8 alone is refused with the width the target has.
    let gso = |feat: usize| {
        serde_json::json!({"backbone": "cached", "slot_input": "features", "feature_grid": 2,
            "num_slots": 3, "int_size": 5, "ext_size": 3, "bck_size": 2, "mlp_hidden": 9,
            "feat": feat, "decoder_hidden": [16], "rel_pos": true, "num_cls": 12})
    };
    let gso_run = |feat: usize, out: &str| {
        let cfg = dir.join(format!("{out}_config.json"));
        std::fs::write(&cfg, gso(feat).to_string()).unwrap();
        let opts = dir.join(format!("{out}.json"));
        std::fs::write(
            &opts,
            r#"{"target_pca": 8, "target_colour": 0.5, "batch": 2, "val_views": 1}"#,
        )
        .unwrap();
        let mut a = norm_args.map(String::from);
        a[6] = s(&dir.join(out)).into();
        a[8] = s(&cfg).into();
        a[10] = s(&opts).into();
        gold(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let o = gso_run(8, "gso8");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("needs the model's `feat` to be 11"),
        "{err}"
    );
    let o = gso_run(11, "gso");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ckpt = dir.join("gso").join("last.safetensors");
    let (tensors, meta) = sago_engine::gold::safetensors::read(&ckpt).unwrap();
    assert!(!tensors.keys().any(|k| k.contains(".cnn.")));
    let state: serde_json::Value =
        serde_json::from_str(&meta[sago_tools::gold_train::STATE_KEY]).unwrap();
    let st = &state["target_stats"];
    assert_eq!(st["colour_mean"].as_array().unwrap().len(), 3, "{st}");
    assert!(st["colour_scale"].as_f64().unwrap() > 0.0, "{st}");
    // The imported model carries the statistics, so it scores and labels scenes from
    // their cached features alone.
    let model = dir.join("gso_model.safetensors");
    let cfg = dir.join("gso_config.json");
    ok(&[
        "import",
        "--checkpoint",
        s(&ckpt),
        "--out",
        s(&model),
        "--config",
        s(&cfg),
    ]);
    // Its τ is the schedule's at the checkpoint's step, the temperature it trained at.
    let st: sago_tools::gold_train::TrainState =
        serde_json::from_str(&meta[sago_tools::gold_train::STATE_KEY]).unwrap();
    let m = sago_tools::gold::load_model(&model).unwrap();
    assert_eq!(m.weights.config.tau, st.options.tau(st.step));
    assert!(m.stats.is_some());
    let o = ok(&["eval", "--model", s(&model), "--data", s(&test), "--json"]);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["views"], 3, "{j}");
    // The features' own identity ceiling is scored for a model that reads them.
    let purity = j["features_identity"]["purity"].as_f64().unwrap();
    assert!(purity > 0.0 && purity <= 1.0, "{j}");
    let purity = j["slot_features_identity"]["purity"].as_f64().unwrap();
    assert!(purity > 0.0 && purity <= 1.0, "{j}");
    // And the share of the target's variance the segments explain, a fraction.
    let share = j["target_segment_share"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share), "{j}");
    let o = ok(&["label", "--model", s(&model), "--data", s(&test), "--json"]);
    let _ = o;
    let f = SceneFile::open(test.join("test_00000.sago")).unwrap();
    let sup = f.supervision().expect("supervision");
    assert!(sup.producer.starts_with("gold-cached-"), "{}", sup.producer);
    assert_eq!(sup.k, 2);
    // On an image, a model that records its features runs their backbone first: here the
    // random weights stand in for the fetched one, in a cache folder of the test.
    let png = dir.join("view.png");
    sago_datasets::image_io::write_png(&png, f.width(), f.height(), 3, f.image(0)).unwrap();
    drop(f);
    let cache = dir.join("cache");
    std::fs::create_dir_all(cache.join("backbones")).unwrap();
    std::fs::copy(&weights, cache.join("backbones/dinov2-vits14.safetensors")).unwrap();
    let with_cache = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_sago-gold"))
            .env("SAGO_CACHE", &cache)
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let inf_image = dir.join("inf");
    with_cache(&[
        "infer",
        "--model",
        s(&model),
        "--image",
        s(&png),
        "--out",
        s(&inf_image),
    ]);
    // On a scene's view it reads the view's features: masks and codes for its 3 slots; a
    // view the scene lacks is named.
    let inf = dir.join("inf_view");
    let scene = test.join("test_00000.sago");
    ok(&[
        "infer",
        "--model",
        s(&model),
        "--scene",
        s(&scene),
        "--view",
        "2",
        "--out",
        s(&inf),
    ]);
    for name in ["overlay.png", "mask_2.png", "attn_0.png", "codes.json"] {
        assert!(inf.join(name).is_file(), "{name}");
    }
    let codes: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(inf.join("codes.json")).unwrap()).unwrap();
    assert_eq!(codes["codes"].as_array().unwrap().len(), 2, "{codes}");
    let read = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("codes.json")).unwrap()).unwrap()
    };
    let inf0 = dir.join("inf_view0");
    ok(&[
        "infer",
        "--model",
        s(&model),
        "--scene",
        s(&scene),
        "--view",
        "0",
        "--out",
        s(&inf0),
    ]);
    // The image is view 0 (a lossless PNG), so its features and logits are the view's.
    assert_eq!(read(&inf_image)["logits"], read(&inf0)["logits"]);
    assert_eq!(
        std::fs::read(inf_image.join("mask_1.png")).unwrap(),
        std::fs::read(inf0.join("mask_1.png")).unwrap()
    );
    let o = gold(&[
        "infer",
        "--model",
        s(&model),
        "--scene",
        s(&scene),
        "--view",
        "3",
        "--out",
        s(&inf),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--view 3") && err.contains("3 views"),
        "{err}"
    );

    // Identity prototypes: one per code (the unused ones zero), unit rows of the target's
    // width, a new model id; a model with them codes each slot by the nearest prototype,
    // its γ the C cosines.
    let proto = dir.join("proto.safetensors");
    ok(&[
        "prototypes",
        "--model",
        s(&model),
        "--data",
        s(&data),
        "--out",
        s(&proto),
    ]);
    let pm = sago_tools::gold::load_model(&proto).unwrap();
    assert_ne!(pm.id, m.id);
    let pst = pm.stats.as_ref().unwrap();
    let width = pst.width();
    assert_eq!(pst.prototypes.len(), pm.weights.config.num_cls * width);
    let norms: Vec<f32> = pst
        .prototypes
        .chunks(width)
        .map(|r| r.iter().map(|v| v * v).sum::<f32>().sqrt())
        .collect();
    assert!(
        norms.iter().all(|&n| n < 1e-6 || (n - 1.0).abs() < 1e-4),
        "{norms:?}"
    );
    assert!(norms.iter().any(|&n| n > 0.5), "{norms:?}");
    // With the objectness axis: the cells' mean, then an axis of unit projection spread.
    assert_eq!(pst.objectness.len(), 2 * width);
    assert!(pst.objectness[width..].iter().any(|&a| a != 0.0));
    let inf_p = dir.join("inf_proto");
    ok(&[
        "infer",
        "--model",
        s(&proto),
        "--scene",
        s(&scene),
        "--view",
        "0",
        "--out",
        s(&inf_p),
        // The masks as the model draws them: the axis's background rule is checked apart.
        "--no-background",
    ]);
    let pc = read(&inf_p);
    for (code, logits) in pc["codes"]
        .as_array()
        .unwrap()
        .iter()
        .zip(pc["logits"].as_array().unwrap())
    {
        let l: Vec<f64> = logits
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(l.iter().all(|v| v.abs() <= 1.0 + 1e-5), "{pc}");
        let best = (0..l.len())
            .max_by(|&a, &b| l[a].total_cmp(&l[b]).then(b.cmp(&a)))
            .unwrap();
        assert_eq!(code.as_u64(), Some(best as u64), "{pc}");
    }
    // The masks are the model's own.
    assert_eq!(
        std::fs::read(inf_p.join("mask_1.png")).unwrap(),
        std::fs::read(inf0.join("mask_1.png")).unwrap()
    );

    // The model records the features it was trained on. Features of the same shape from
    // another layer are refused by name; labelling caches the model's own first, here from
    // the random weights standing in for the fetched backbone in a cache folder of the test.
    let id = SceneFile::open(&scene)
        .unwrap()
        .features()
        .unwrap()
        .backbone
        .to_string();
    assert_eq!(m.stats.as_ref().unwrap().features, id);
    let other = train.join("train_00001.sago");
    let o = ok(&[
        "features",
        "--data",
        s(&other),
        "--weights",
        s(&weights),
        "--image-size",
        "28",
        "--layer",
        "1",
        "--json",
    ]);
    assert_eq!(
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["scenes_written"],
        1
    );
    let o = gold(&["eval", "--model", s(&model), "--data", s(&other), "--json"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("the model was trained on")
            && err.contains("--layer 2 --image-size 28"),
        "{err}"
    );
    // Labelling keeps the scene's other features (refused, not overwritten).
    let o = gold(&["label", "--model", s(&model), "--data", s(&other)]);
    assert!(!o.status.success());
    let f = SceneFile::open(&other).unwrap();
    assert!(f.features().unwrap().backbone.contains(" layer 1 "));
    assert!(f.supervision().is_none());
    drop(f);
    // A scene without features gets the model's own before it is labelled.
    let fresh = dir.join("fresh.sago");
    let scene_cfg = SynthConfig {
        views: 2,
        width: 32,
        height: 32,
        supersample: 1,
        points: 100,
        threads: 1,
        ..SynthConfig::default()
    };
    sago_datasets::write_scene(
        &fresh,
        &sago_datasets::synth::generate_scene(99, &scene_cfg),
    )
    .unwrap();
    with_cache(&["label", "--model", s(&model), "--data", s(&fresh), "--json"]);
    let f = SceneFile::open(&fresh).unwrap();
    assert_eq!(f.features().unwrap().backbone, id);
    assert!(f.supervision().unwrap().producer.starts_with(&m.id));
    assert_eq!(f.supervision().unwrap().masks.len(), 2 * 2 * 32 * 32);
    drop(f);
    std::fs::remove_dir_all(&dir).ok();
}

/// `sago-gold features --backbone efficientnet-lite0`: random weights of the real shapes,
/// marked as the pinned file's conversion, stand in for the fetched file in a cache folder
/// of the test. Stage 3 at 32 px is a 4×4×40 map; the id names the backbone, the stage, the
/// size and the weights, and rebuilds the same spec.
#[test]
fn efficientnet_features_are_cached_from_the_fetched_file() {
    use sago_tools::backbone::features::{parse_id, FeatureSpec};
    let dir = tmp("effnet");
    let data = dir.join("ds");
    let spec = DatasetSpec {
        seed: 3,
        train: 1,
        test: 1,
        scene: SynthConfig {
            views: 2,
            width: 32,
            height: 24,
            supersample: 1,
            points: 100,
            threads: 1,
            ..SynthConfig::default()
        },
    };
    write_dataset(&data, &spec, |_, _| {}).unwrap();
    let pinned = sago_tools::backbone::pinned("efficientnet-lite0").unwrap();
    let meta = BTreeMap::from([(
        "source_sha256".to_string(),
        pinned.member_sha256.to_string(),
    )]);
    let w = sago_engine::gold::effnet::random_weights(11);
    let bytes = sago_engine::gold::safetensors::serialize(&w, &meta);
    let cache = dir.join("cache");
    std::fs::create_dir_all(cache.join("backbones")).unwrap();
    let fetched = cache.join("backbones/efficientnet-lite0.safetensors");
    std::fs::write(&fetched, &bytes).unwrap();
    let run = |extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_sago-gold"))
            .env("SAGO_CACHE", &cache)
            .args([
                "features",
                "--backbone",
                "efficientnet-lite0",
                "--data",
                s(&data),
            ])
            .args(extra)
            .arg("--json")
            .output()
            .unwrap();
        (o.status.success(), o)
    };
    let (okay, o) = run(&["--layer", "3", "--image-size", "32"]);
    assert!(okay, "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (
            j["scenes_written"].clone(),
            j["views"].clone(),
            j["grid"].clone(),
            j["channels"].clone()
        ),
        (2.into(), 4.into(), 4.into(), 40.into()),
        "{j}"
    );
    let f = SceneFile::open(data.join("train/train_00000.sago")).unwrap();
    let x = f.features().expect("features section");
    assert_eq!((x.grid_h, x.grid_w, x.channels), (4, 4, 40));
    let id = x.backbone.to_string();
    assert!(
        id.starts_with("efficientnet-lite0 layer 3 32px weights "),
        "{id}"
    );
    assert_eq!(parse_id(&id), Some(("efficientnet-lite0", 3, 32)));
    let v0: Vec<f32> = f
        .features_view(0)
        .unwrap()
        .iter()
        .map(|&b| half::f16::from_bits(b).to_f32())
        .collect();
    assert_eq!(v0.len(), 4 * 4 * 40);
    assert!(v0.iter().all(|v| v.is_finite()) && v0.iter().any(|&v| v != 0.0));
    drop(f);
    // The id rebuilds the same spec from the same file; a second run leaves the scenes.
    let again = FeatureSpec::new("efficientnet-lite0", 3, 32, Some(&fetched), &mut |_| {}).unwrap();
    assert_eq!(again.id, id);
    let (okay, o) = run(&["--layer", "3", "--image-size", "32"]);
    assert!(okay, "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["scenes_unchanged"], 2, "{j}");
    // A stage beyond the seventh is refused, naming the flag.
    let (okay, o) = run(&["--layer", "8", "--image-size", "32"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !okay && err.contains("--layer 8") && err.contains("1..=7"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
