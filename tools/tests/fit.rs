//! sago-fit end to end on a small generated scene with oracle supervision: it must learn
//! the views and the identities within a CI-sized number of iterations, and write the
//! run's outputs; bad requests fail with clear errors.

use std::process::Command;

/// Thresholds for this small fit (8 views of 48×48, 300 iterations, span identity,
/// densified at 100, 150 and 200; measured on lavapipe: PSNR 23.08 dB, FG-ARI 0.986 with the
/// span learning-rate scaling, 22.6 dB and 0.962 before it; 21.3 dB and 0.945 without
/// densification). The full-size targets are checked by `fits_the_standard_scene_to_quality`.
const MIN_PSNR: f64 = 21.0;
const MIN_FG_ARI: f64 = 0.9;

/// The same fit's all-pixel scores: the share of ground-truth background pixels rendered
/// as the background, and ARI-A (measured on lavapipe: 0.986 and 0.940, FG-ARI 0.955; the
/// demo's oracle fit, 128 px, gives ARI-A 0.974). Before backgrounds rendered as the zero
/// feature, the table took the object code nearest zero.
const MIN_BACKGROUND_KEPT: f64 = 0.8;
const MIN_ARI_A: f64 = 0.7;

/// The same small fit on GT-derived GOLD labels (`fits_with_a_supervision_section`): FG-ARI
/// 0.914 at `lambda_feature` 0.01, 0.894–0.898 at the default 0.002 while every opaque
/// pixel took its nearest code; 0.831 once a pixel whose feature is nearer 0 than every code
/// renders as the background (object pixels at the edges, of 48 px views, now count as a
/// segment of their own), with ARI-A, which that change raised, checked beside it
/// (measured 0.893, mIoU 0.832).
const MIN_GOLD_FG_ARI: f64 = 0.78;
const MIN_GOLD_ARI_A: f64 = 0.8;

/// The CI-sized fits (100–300 iterations) fit the identity at every iteration: the default
/// every third leaves them a third as many identity steps (the cross-scene test's first
/// scene, 100 iterations: FG-ARI 0.792 at 3, 0.829 at 1; the demo's 600 iterations lose
/// nothing, see `FitConfig::identity_interval`).
const EVERY_ITERATION_IDENTITY: &str = "identity_interval=1";

/// An empty per-process scratch folder for one test.
fn fresh_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("sago-fit-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The small generated scene of the CI fits: 8 views of 48×48, 1500 initial points.
fn small_scene(seed: u64) -> sago_datasets::Scene {
    let cfg = sago_datasets::synth::SynthConfig {
        views: 8,
        width: 48,
        height: 48,
        points: 1500,
        ..Default::default()
    };
    sago_datasets::synth::generate_scene(seed, &cfg)
}

#[test]
fn fits_a_small_scene_and_writes_the_run() {
    let dir = fresh_dir("test");
    let scene = small_scene(3);
    let path = dir.join("scene.sago");
    sago_datasets::write_scene(&path, &scene).unwrap();
    let out = dir.join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--iterations",
            "300",
            "--identity",
            "span",
            "--set",
            EVERY_ITERATION_IDENTITY,
            "--set",
            "densify_from=50",
            "--set",
            "densify_until=250",
            "--set",
            "densify_interval=50",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-fit: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let run: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let psnr = run["psnr"].as_f64().unwrap();
    let fg_ari = run["fg_ari"].as_f64().unwrap();
    eprintln!(
        "small fit: PSNR {psnr:.2} dB, FG-ARI {fg_ari:.3}, {} it/s",
        run["iters_per_s"]
    );
    assert!(psnr >= MIN_PSNR, "PSNR {psnr}");
    // Densified at iterations 100, 150 and 200: the count changed from the initial points.
    assert_eq!(run["densifications"], 3);
    assert_eq!(run["initial_gaussians"], 1500);
    assert_ne!(run["num_gaussians"], 1500, "densification changed nothing");
    assert!(fg_ari >= MIN_FG_ARI, "FG-ARI {fg_ari}");
    assert_eq!(run["supervision"], "oracle");
    // The background renders as the background (the zero feature, no code), not as the
    // nearest object code.
    let (mut bg, mut bg_kept) = (0u64, 0u64);
    for v in 0..8 {
        let read = |suffix: &str| {
            let p = out.join(format!("labels/{v:04}{suffix}"));
            sago_datasets::image_io::read_label_png(&p).unwrap().2
        };
        for (g, p) in read(".gt.png").iter().zip(read(".pred.png")) {
            bg += (*g == 0) as u64;
            bg_kept += (*g == 0 && p == 0) as u64;
        }
    }
    let bg_share = bg_kept as f64 / bg.max(1) as f64;
    let ari_a = run["ari_a"].as_f64().unwrap();
    eprintln!("small fit: ARI-A {ari_a:.3}, background kept {bg_share:.3}");
    assert!(
        bg > 0 && bg_share >= MIN_BACKGROUND_KEPT,
        "background {bg_share}"
    );
    assert!(ari_a >= MIN_ARI_A, "ARI-A {ari_a}");
    // Each code's Gaussians as their own point cloud, the background's apart, and the
    // identity-coloured cloud with all of them.
    let parts = run["objects"].as_array().unwrap();
    assert!(parts.len() >= 2, "{parts:?}");
    let mut total = 0;
    for p in parts {
        let g = sago_tools::ply::read_ply(&out.join(p["file"].as_str().unwrap())).unwrap();
        assert_eq!(g.len() as u64, p["gaussians"].as_u64().unwrap());
        total += g.len();
    }
    assert!(parts.iter().any(|p| p["code"].is_null()), "{parts:?}");
    let coloured = sago_tools::ply::read_ply(&out.join("point_cloud_identity.ply")).unwrap();
    assert_eq!((coloured.len(), coloured.channels), (total, 0));
    assert_eq!(total as u64, run["num_gaussians"].as_u64().unwrap());
    for f in [
        "point_cloud.ply",
        "codebook.npy",
        "run.json",
        "config.toml",
        "renders/rgb_0000.png",
        "renders/id_0007.png",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    // The exported point cloud carries D = 122 identity features and renders again.
    let g = sago_tools::ply::read_ply(&out.join("point_cloud.ply")).unwrap();
    assert_eq!(g.channels, 122);
    let (shape, _) = sago_tools::npy::read_f32(&out.join("codebook.npy")).unwrap();
    assert_eq!(shape[1], 122);

    // The saved configuration reads back as a configuration, and a bad key is named.
    let saved = sago_tools::fit::FitConfig::from_toml_file(&out.join("config.toml")).unwrap();
    assert_eq!(saved.iterations, 300);
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "iterations = 5\nlearning_rate_typo = 1.0\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--config",
            bad.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("learning_rate_typo"),
        "{err}"
    );

    // An unknown --set key is refused, naming it.
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args(["--out", out.to_str().unwrap(), "--set", "densify_untill=5"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("densify_untill"), "{err}");

    // --resume continues from the checkpoint written at the end.
    assert!(out.join("checkpoint.sagockpt").is_file());
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--resume",
            "--iterations",
            "320",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "resume: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let resumed: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(resumed["resumed_from"], 300);
    assert_eq!(resumed["iterations"], 320);
    assert!(
        resumed["psnr"].as_f64().unwrap() >= psnr - 1.0,
        "resuming lost the fit"
    );
    // A damaged checkpoint is refused, naming the file.
    let ck = out.join("checkpoint.sagockpt");
    let bytes = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &bytes[..bytes.len() / 2]).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--resume",
            "--iterations",
            "340",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("checkpoint.sagockpt") && err.contains("truncated"),
        "{err}"
    );

    // Ctrl-C (SIGINT) stops the fit with a checkpoint that --resume continues.
    let intr = dir.join("interrupted");
    let child = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args([
            "--out",
            intr.to_str().unwrap(),
            "--iterations",
            "100000",
            "--identity",
            "span",
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_secs(4));
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("interrupted"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(intr.join("checkpoint.sagockpt").is_file());

    // GOLD supervision on a scene without a supervision section is a clear error.
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args(["--out", out.to_str().unwrap(), "--supervision", "gold"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no supervision section"));
    std::fs::remove_dir_all(&dir).ok();
}

/// Colour-only fit of the real fox photos (no masks): imported small, fitted briefly from
/// random points; it must run, improve on the initial render and write no identity outputs.
/// Skipped when the shared reference data is absent.
#[test]
fn colour_only_fit_of_the_fox_photos() {
    let fox = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/fox");
    if !fox.join("transforms.json").is_file() {
        eprintln!("skipping: {} is absent", fox.display());
        return;
    }
    let dir = fresh_dir("fox");
    let scene = dir.join("fox.sago");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-import"))
        .args([
            "nerf",
            fox.to_str().unwrap(),
            scene.to_str().unwrap(),
            "--skip-missing",
            "--max-size",
            "40",
        ])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "import: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let cfg = dir.join("fit.toml");
    std::fs::write(
        &cfg,
        "random_init_points = 4000\nsh_degree_max = 0\nselective_adam = true\n",
    )
    .unwrap();
    let run = |iters: &str, out: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
            .arg(&scene)
            .args([
                "--out",
                dir.join(out).to_str().unwrap(),
                "--supervision",
                "none",
                "--iterations",
                iters,
            ])
            .args(["--config", cfg.to_str().unwrap(), "--json"])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "sago-fit: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let before = run("1", "r1")["psnr"].as_f64().unwrap();
    let after = run("150", "r150");
    let psnr = after["psnr"].as_f64().unwrap();
    eprintln!("fox, colour only: PSNR {before:.2} dB after 1 iteration, {psnr:.2} dB after 150");
    assert!(psnr > before + 2.0, "PSNR {before} -> {psnr}");
    assert_eq!(after["supervision"], "none");
    assert!(after["fg_ari"].is_null());
    assert!(!dir.join("r150/codebook.npy").exists());
    assert_eq!(
        sago_tools::ply::read_ply(&dir.join("r150/point_cloud.ply"))
            .unwrap()
            .channels,
        0
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// GOLD-style supervision written into the container: the fitter builds its target from
/// the section's soft masks, argmax γ codes and codebook (here derived from the GT, so the
/// identities are learnable), exports that codebook's width, and says where it came from.
#[test]
fn fits_with_a_supervision_section() {
    let dir = fresh_dir("gold");
    let mut scene = small_scene(5);
    let plain = dir.join("plain.sago");
    sago_datasets::write_scene(&plain, &scene).unwrap();
    let (k, c, d) = (7usize, 11usize, 16usize);
    let px = 48 * 48;
    let views = scene.cameras.len();
    let inst: Vec<u32> = match scene.masks.as_ref().unwrap() {
        sago_datasets::Masks::U8(m) => m.iter().map(|&x| x as u32).collect(),
        sago_datasets::Masks::U16(m) => m.iter().map(|&x| x as u32).collect(),
    };
    let mut masks = vec![0u8; views * k * px];
    let mut logits = vec![0f32; views * k * c];
    for v in 0..views {
        for p in 0..px {
            let id = inst[v * px + p] as usize;
            if (1..=k).contains(&id) {
                masks[(v * k + id - 1) * px + p] = 255;
            }
        }
        for (j, &class) in scene.instance_classes.iter().enumerate().take(k) {
            logits[(v * k + j) * c + class as usize % c] = 5.0;
        }
    }
    let mut r = 0x1234_5678u32;
    let codebook: Vec<f32> = (0..c * d)
        .map(|_| {
            r ^= r << 13;
            r ^= r >> 17;
            r ^= r << 5;
            (r as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
        .collect();
    scene.supervision = Some(sago_datasets::Supervision {
        k: k as u32,
        c: c as u32,
        d: d as u32,
        producer: "test-gt-derived".into(),
        masks,
        logits,
        codebook,
    });
    let path = dir.join("labelled.sago");
    sago_datasets::write_scene(&path, &scene).unwrap();
    let out = dir.join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args(["--out", out.to_str().unwrap(), "--iterations", "300"])
        .args(["--supervision", "gold", "--identity", "span", "--json"])
        .args(["--set", EVERY_ITERATION_IDENTITY])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-fit: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let run: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let fg_ari = run["fg_ari"].as_f64().unwrap();
    let ari_a = run["ari_a"].as_f64().unwrap();
    eprintln!(
        "section-supervised fit: FG-ARI {fg_ari:.3}, ARI-A {ari_a:.3}, mIoU {}, PSNR {}, consensus {}",
        run["miou"],
        run["psnr"], run["consensus_changed"]
    );
    assert!(fg_ari >= MIN_GOLD_FG_ARI, "FG-ARI {fg_ari}");
    assert!(ari_a >= MIN_GOLD_ARI_A, "ARI-A {ari_a}");
    assert_eq!(run["supervision"], "gold");
    assert_eq!(run["supervision_producer"], "test-gt-derived");
    let (shape, _) = sago_tools::npy::read_f32(&out.join("codebook.npy")).unwrap();
    assert_eq!(shape, vec![c, d]);
    let g = sago_tools::ply::read_ply(&out.join("point_cloud.ply")).unwrap();
    assert_eq!(g.channels, d);
    // The default consensus rounds, at 1/3, 1/2, 2/3 and 5/6 of the run; the labels here
    // agree between views, so the rounds keep the fit's identity.
    let at: Vec<u64> = run["consensus_changed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r[0].as_u64().unwrap())
        .collect();
    assert_eq!(at, [99, 150, 201, 249], "{run}");

    // Consensus rounds: the first object's code is wrong in two views; at half the run every
    // mask takes the code the fit renders most over its pixels, which for those two is the
    // other views' code again.
    let sup = scene.supervision.as_mut().unwrap();
    let class0 = scene.instance_classes[0] as usize % c;
    for v in [0, 1] {
        let l = &mut sup.logits[v * k * c..(v * k + 1) * c];
        l[class0] = 0.0;
        l[(class0 + 1) % c] = 5.0;
    }
    let noisy = dir.join("noisy.sago");
    sago_datasets::write_scene(&noisy, &scene).unwrap();
    let out = dir.join("run_consensus");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&noisy)
        .args(["--out", out.to_str().unwrap(), "--iterations", "300"])
        .args(["--supervision", "gold", "--identity", "span", "--json"])
        .args(["--set", "gold_consensus=[0.5]"])
        .args(["--set", EVERY_ITERATION_IDENTITY])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-fit: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let run: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rounds = run["consensus_changed"].as_array().unwrap();
    assert_eq!(rounds.len(), 1, "{run}");
    assert_eq!(rounds[0][0], 150, "{run}");
    assert!(rounds[0][1].as_u64().unwrap() >= 2, "{run}");
    let fg_ari = run["fg_ari"].as_f64().unwrap();
    assert!(fg_ari >= MIN_GOLD_FG_ARI, "FG-ARI after consensus {fg_ari}");

    // A scene without the section asked for gold is a clear error.
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&plain)
        .args([
            "--out",
            dir.join("x").to_str().unwrap(),
            "--supervision",
            "gold",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("plain.sago") && err.contains("sago-gold label"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The fit issue's quality check at full size, on the standard scene (`sago-bench fit`'s:
/// 60 views of 128×128, 30 000 initial points from the generator), oracle supervision, span
/// identity, SH degree 1, no densification (the small-scene test covers it). Measured on
/// lavapipe (2 cores) with exactly these settings: PSNR 28.96 dB, FG-ARI 1.000 in 200
/// iterations, 299 s (debug build, validation on). The bound is the 28 dB, 0.96 dB
/// under that, for other devices' rounding and the order of the atomic adds. So short a run
/// is enough on this scene with these points, not on every scene: the previous test scene
/// (seed 0, 10 000 points) needed 3 000 iterations and densification for 28.44 dB (3 031 s on
/// one lavapipe thread), and another generated scene from 30 000 points reached 24.80 dB in
/// 250 iterations.
const STD_ITERATIONS: u32 = 200;
const STD_MIN_PSNR: f64 = 28.0;

/// The standard scene holds one object, so its FG-ARI is 1 when every object pixel takes
/// one label and exactly 0 as soon as any takes a second (its edge pixels rendering as the
/// background since a feature nearer 0 than every code is the background's): the object's
/// IoU and the all-pixel ARI are checked instead. Measured: mIoU 0.897 and 0.900, ARI-A
/// 0.940 (FG-ARI 0.000; 1.000 when every opaque pixel took its nearest code).
const STD_MIN_MIOU: f64 = 0.85;
const STD_MIN_ARI_A: f64 = 0.85;

#[test]
fn fits_the_standard_scene_to_quality() {
    let dir = fresh_dir("std");
    let cfg = sago_datasets::synth::SynthConfig::standard();
    let scene = sago_datasets::synth::generate_scene(sago_datasets::synth::STANDARD_SEED, &cfg);
    let path = dir.join("standard.sago");
    sago_datasets::write_scene(&path, &scene).unwrap();
    let out = dir.join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .arg(&path)
        .args([
            "--out",
            out.to_str().unwrap(),
            "--iterations",
            &STD_ITERATIONS.to_string(),
        ])
        .args(["--identity", "span", "--json"])
        .args([
            "--set",
            "sh_degree_max=1",
            "--set",
            "sh_degree_interval=100",
        ])
        .args([
            "--set",
            "densify_interval=0",
            "--set",
            "opacity_reset_interval=0",
        ])
        .args(["--set", "checkpoint_interval=0"])
        .args(["--set", EVERY_ITERATION_IDENTITY])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-fit: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let run: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (psnr, ari_a, miou) = (
        run["psnr"].as_f64().unwrap(),
        run["ari_a"].as_f64().unwrap(),
        run["miou"].as_f64().unwrap(),
    );
    eprintln!(
        "standard scene: PSNR {psnr:.2} dB, ARI-A {ari_a:.4}, mIoU {miou:.4}, FG-ARI {}, {} Gaussians, {:.0} s",
        run["fg_ari"],
        run["num_gaussians"],
        run["seconds"].as_f64().unwrap()
    );
    assert!(psnr >= STD_MIN_PSNR, "PSNR {psnr}");
    assert!(miou >= STD_MIN_MIOU, "mIoU {miou}");
    assert!(ari_a >= STD_MIN_ARI_A, "ARI-A {ari_a}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sago-fit --demo --cross-scene` at a test size (three scenes of 4 views of 32×32, a
/// short fit, oracle supervision): the three scenes share classes, the identity sheet has one
/// row per scene and a render | code map pair per view, every class shared between scenes
/// takes its own code (oracle: its class id), hence one palette colour, in each of them, and
/// the purity agrees with `sago-eval run` on the same folder.
#[test]
fn cross_scene_demo_shares_codes_across_scenes() {
    use std::collections::BTreeMap;
    let dir = fresh_dir("cross");
    let out = dir.join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
        .args(["--demo", "--cross-scene", "--demo-size", "4x32"])
        .args(["--supervision", "oracle"])
        .args(["--set", EVERY_ITERATION_IDENTITY])
        .args([
            "--iterations",
            "100",
            "--json",
            "--out",
            out.to_str().unwrap(),
        ])
        .env("SAGO_CACHE", dir.join("cache"))
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-fit: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let sum: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let on_disk: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("cross_scene.json")).unwrap()).unwrap();
    assert_eq!(sum, on_disk);
    assert_eq!(sum["supervision"], "oracle");
    let scenes = sum["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 3);
    let classes: Vec<Vec<u64>> = scenes
        .iter()
        .map(|s| {
            s["classes"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| c.as_u64().unwrap())
                .collect()
        })
        .collect();
    for (k, a) in classes.iter().enumerate() {
        let shares = classes
            .iter()
            .enumerate()
            .any(|(j, b)| j != k && a.iter().filter(|c| b.contains(c)).count() >= 2);
        assert!(shares, "scene {k} ({a:?}) shares < 2 classes: {classes:?}");
    }
    // Each scene's numbers are its run.json's.
    for s in scenes {
        let run: serde_json::Value = serde_json::from_slice(
            &std::fs::read(out.join(s["dir"].as_str().unwrap()).join("run.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(s["psnr"], run["psnr"]);
        assert_eq!(s["fg_ari"], run["fg_ari"]);
        assert!(run["fg_ari"].as_f64().unwrap() >= 0.8, "{run}");
    }

    // The sheet: 3 rows of 4 views, each a render and a code map, tiles enlarged alike.
    let sheet = sago_datasets::image_io::read_image(&out.join("identity_sheet.png")).unwrap();
    let t = 32 * sago_tools::report::sheet_scale(32);
    assert_eq!(t, 128);
    let (w, h) = sago_tools::report::identity_sheet_size(3, 4, t, t);
    assert_eq!((sheet.width, sheet.height), (w, h));
    assert_eq!(sum["sheet"]["width"], w);
    assert_eq!(sum["sheet"]["height"], h);
    assert_eq!(sum["sheet"]["rows"], 3);
    assert_eq!(sum["sheet"]["views_per_row"], 4);

    // Per scene and class, the colours of the code map over the class's pixels: a class
    // shared by scenes must mostly take one colour, its code's, in each of them.
    let mut majority: BTreeMap<u32, Vec<[u8; 3]>> = BTreeMap::new();
    for s in scenes {
        let sd = out.join(s["dir"].as_str().unwrap());
        let run: serde_json::Value =
            serde_json::from_slice(&std::fs::read(sd.join("run.json")).unwrap()).unwrap();
        let class_of = |v: u16| {
            run["instance_classes"][v.to_string()]
                .as_u64()
                .map(|c| c as u32)
        };
        let mut counts: BTreeMap<u32, BTreeMap<[u8; 3], u64>> = BTreeMap::new();
        for v in 0..4 {
            let (_, _, gt) =
                sago_datasets::image_io::read_label_png(&sd.join(format!("labels/{v:04}.gt.png")))
                    .unwrap();
            let id =
                sago_datasets::image_io::read_image(&sd.join(format!("renders/id_{v:04}.png")))
                    .unwrap()
                    .to_rgb();
            for (p, &g) in gt.iter().enumerate() {
                if let Some(c) = (g != 0).then(|| class_of(g)).flatten() {
                    let rgb = [id[3 * p], id[3 * p + 1], id[3 * p + 2]];
                    *counts.entry(c).or_default().entry(rgb).or_default() += 1;
                }
            }
        }
        for (c, by_colour) in counts {
            let top = by_colour.iter().max_by_key(|e| *e.1).map(|e| *e.0).unwrap();
            majority.entry(c).or_default().push(top);
        }
    }
    let mut shared = 0;
    for (c, tops) in &majority {
        if tops.len() > 1 {
            shared += 1;
            for top in tops {
                assert_eq!(*top, sago_tools::palette(*c), "class {c}: {tops:?}");
            }
        }
    }
    assert!(shared >= 2, "{majority:?}");

    // The purity is the one `sago-eval run` finds in the same folder.
    let purity = sum["identity"]["scores"]["purity"].as_f64().unwrap();
    eprintln!(
        "cross-scene demo: purity {purity:.4}, {}",
        sum["identity"]["scores"]
    );
    assert!(purity > 0.85, "purity {purity}");
    let o = Command::new(env!("CARGO_BIN_EXE_sago-eval"))
        .args(["run", out.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sago-eval: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let eval: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(eval["identity"]["scores"], sum["identity"]["scores"]);
    assert_eq!(eval["identity"]["counts"], sum["identity"]["counts"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Combinations `--cross-scene` cannot serve are refused, saying why, before any fit.
#[test]
fn cross_scene_refuses_bad_combinations() {
    let dir = fresh_dir("cross-bad");
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_sago-fit"))
            .args(args)
            .env("SAGO_CACHE", dir.join("cache"))
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let out = dir.join("run");
    let out = out.to_str().unwrap();
    for (args, expect) in [
        (&["--cross-scene", "--out", out][..], "use it with --demo"),
        (
            &["scene.sago", "--cross-scene", "--out", out],
            "use it with --demo",
        ),
        (&["--demo", "--cross-scene", "scene.sago"], "give no SCENE"),
        (
            &["--demo", "--cross-scene", "--resume", "--out", out],
            "--resume",
        ),
        (
            &[
                "--demo",
                "--cross-scene",
                "--supervision",
                "none",
                "--out",
                out,
            ],
            "oracle or gold",
        ),
        (
            &[
                "--demo",
                "--cross-scene",
                "--supervision",
                "sam",
                "--out",
                out,
            ],
            "--supervision must be",
        ),
        (
            &["--demo", "--cross-scene", "--demo-size", "4x8"],
            "--demo-size must be",
        ),
        (
            &["--cross-scene", "--demo-size", "4x32"],
            "use it with --demo",
        ),
        (
            &["--batch", out, "--cross-scene", "--out", out],
            "--batch fits a split",
        ),
    ] {
        let err = run(args);
        assert!(err.contains(expect), "{args:?}: {err}");
    }
    // Nothing was generated or written for a refused request.
    assert!(!dir.join("run").exists() && !dir.join("cache").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A configuration file's `supervision` holds unless `--supervision` overrides it: `gold`
/// from the file refuses a scene without a supervision section (naming it), and the flag
/// `oracle` fits the same scene; the run records the supervision it used.
#[test]
fn supervision_comes_from_the_config_file_unless_the_flag_is_given() {
    let dir = fresh_dir("supcfg");
    let path = dir.join("scene.sago");
    sago_datasets::write_scene(&path, &small_scene(5)).unwrap();
    let cfg = dir.join("gold.toml");
    std::fs::write(&cfg, "supervision = \"gold\"\n").unwrap();
    let fit = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_sago-fit"))
            .arg(&path)
            .args(["--config", cfg.to_str().unwrap(), "--out"])
            .arg(dir.join("run"))
            .args(["--iterations", "2", "--identity", "span", "--json"])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = fit(&[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("scene.sago") && err.contains("no supervision section"),
        "{err}"
    );
    let o = fit(&["--supervision", "oracle"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(run["supervision"], "oracle", "{run}");
}
