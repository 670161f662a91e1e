//! `sago-eval` end to end on fixture label images and a fixture run directory.

use std::path::{Path, PathBuf};
use std::process::Command;

use sago_datasets::image_io::{read_image, write_png, write_png_u16};
use sago_engine::metrics::{label_metrics, psnr, ssim, IdentityConfusion, LabelOptions};
use serde_json::Value;

fn eval() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sago-eval"))
}

fn fresh_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sago-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Allowed difference between scores printed as JSON by the binary and the library's: the
/// JSON writer prints the shortest decimal that reads back to the same f64.
const JSON_TOL: f64 = 0.0;

fn num(v: &Value) -> Option<f64> {
    v.as_f64()
}

fn assert_score(got: &Value, want: Option<f64>, what: &str) {
    match want {
        Some(w) => {
            let g = num(got).unwrap_or_else(|| panic!("{what}: expected {w}, got {got}"));
            assert!((g - w).abs() <= JSON_TOL, "{what}: {g} vs {w}");
        }
        None => assert!(got.is_null(), "{what}: expected null, got {got}"),
    }
}

/// A W×H label image of rectangles `(x0, y0, x1, y1, value)` over `fill`.
fn rects(w: usize, h: usize, fill: u16, rs: &[(usize, usize, usize, usize, u16)]) -> Vec<u16> {
    let mut img = vec![fill; w * h];
    for &(x0, y0, x1, y1, v) in rs {
        for y in y0..y1 {
            for x in x0..x1 {
                img[y * w + x] = v;
            }
        }
    }
    img
}

fn write_u8(path: &Path, w: usize, h: usize, v: &[u16]) {
    let bytes: Vec<u8> = v.iter().map(|&x| x as u8).collect();
    write_png(path, w as u32, h as u32, 1, &bytes).unwrap();
}

#[test]
fn labels_json_matches_the_library_for_8_and_16_bit_pngs() {
    let d = fresh_dir("labels");
    let (w, h) = (24, 16);
    let gt = rects(
        w,
        h,
        0,
        &[(2, 2, 10, 10, 1), (12, 3, 20, 12, 2), (5, 11, 9, 15, 3)],
    );
    let pred = rects(w, h, 7, &[(3, 2, 10, 10, 300), (12, 4, 21, 12, 1000)]);
    write_u8(&d.join("gt.png"), w, h, &gt);
    write_png_u16(&d.join("pred.png"), w as u32, h as u32, &pred).unwrap();
    let out = eval()
        .args(["labels", "--json", "--gt"])
        .arg(d.join("gt.png"))
        .arg("--pred")
        .arg(d.join("pred.png"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 5, "{v}");
    let m = label_metrics(&gt, &pred, &LabelOptions::default()).unwrap();
    assert_score(&v["ari_a"], Some(m.ari_a), "ari_a");
    assert_score(&v["fg_ari"], m.fg_ari, "fg_ari");
    assert_score(&v["ami_a"], Some(m.ami_a), "ami_a");
    assert_score(&v["fg_ami"], m.fg_ami, "fg_ami");
    assert_score(&v["miou"], m.miou, "miou");
    assert!(m.miou.unwrap() > 0.3 && m.miou.unwrap() < 1.0);

    // An all-background GT: FG scores and mIoU are null, not 0.
    write_u8(&d.join("bg.png"), w, h, &vec![0; w * h]);
    let out = eval()
        .args(["labels", "--json", "--gt"])
        .arg(d.join("bg.png"))
        .arg("--pred")
        .arg(d.join("pred.png"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        v["fg_ari"].is_null() && v["fg_ami"].is_null() && v["miou"].is_null(),
        "{v}"
    );

    // Different sizes: a failure that names the prediction.
    write_u8(&d.join("small.png"), 4, 4, &[0; 16]);
    let out = eval()
        .args(["labels", "--gt"])
        .arg(d.join("gt.png"))
        .arg("--pred")
        .arg(d.join("small.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("small.png") && err.contains("24x16"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A view of scene `s`: GT instances and the predicted ID map (code + 1, 0 = background).
struct View {
    gt: Vec<u16>,
    pred: Vec<u16>,
}

const W: usize = 20;
const H: usize = 12;

fn write_scene(root: &Path, name: &str, record: &str, views: &[View]) {
    let dir = root.join(name);
    std::fs::create_dir_all(dir.join("labels")).unwrap();
    std::fs::write(dir.join("run.json"), record).unwrap();
    for (i, v) in views.iter().enumerate() {
        write_u8(&dir.join(format!("labels/view{i:03}.gt.png")), W, H, &v.gt);
        write_png_u16(
            &dir.join(format!("labels/view{i:03}.pred.png")),
            W as u32,
            H as u32,
            &v.pred,
        )
        .unwrap();
    }
}

#[test]
fn run_directory_tables_aggregate_and_identity() {
    let root = fresh_dir("run");
    // Scene a: two views; instance 1 is class 0, instance 2 is class 3. The fit predicts
    // class 0 as code 4 (value 5) and class 3 as code 1 (value 2), with some errors.
    let a = vec![
        View {
            gt: rects(W, H, 0, &[(1, 1, 8, 8, 1), (10, 2, 18, 10, 2)]),
            pred: rects(
                W,
                H,
                0,
                &[(1, 1, 8, 7, 5), (10, 2, 18, 10, 2), (15, 8, 18, 10, 5)],
            ),
        },
        View {
            gt: rects(W, H, 0, &[(2, 2, 9, 9, 1), (11, 1, 19, 9, 2)]),
            pred: rects(W, H, 0, &[(2, 2, 9, 9, 5), (11, 1, 19, 9, 2)]),
        },
    ];
    write_scene(
        &root,
        "scene_a",
        r#"{"scene":"scene_a","supervision":"gold","iterations":3000,"num_gaussians":12345,
            "seconds":12.5,"psnr":30.0,"ssim":0.9,"fg_ari":0.1,"instance_classes":{"1":0,"2":3}}"#,
        &a,
    );
    // Scene b: class 3 appears as instance 1 and is again predicted as code 1; one view has
    // no foreground at all.
    let b = vec![
        View {
            gt: rects(W, H, 0, &[(4, 3, 12, 11, 1)]),
            pred: rects(W, H, 0, &[(4, 3, 12, 11, 2), (0, 0, 2, 2, 9)]),
        },
        View {
            gt: vec![0; W * H],
            pred: rects(W, H, 0, &[(0, 0, 5, 5, 2)]),
        },
    ];
    write_scene(
        &root,
        "scene_b",
        r#"{"scene":"scene_b","psnr":28.0,"ssim":0.8,"instance_classes":{"1":3}}"#,
        &b,
    );
    // Scene b also has a ground-truth view and its render: PSNR and SSIM come from them.
    let gt_rgb: Vec<u8> = (0..W * H * 3).map(|i| (i * 37 % 251) as u8).collect();
    let render: Vec<u8> = gt_rgb.iter().map(|&v| v.saturating_add(9)).collect();
    std::fs::create_dir_all(root.join("scene_b/images")).unwrap();
    write_png(
        &root.join("scene_b/images/v0.gt.png"),
        W as u32,
        H as u32,
        3,
        &gt_rgb,
    )
    .unwrap();
    write_png(
        &root.join("scene_b/images/v0.render.png"),
        W as u32,
        H as u32,
        3,
        &render,
    )
    .unwrap();
    let psnr_b = psnr(&gt_rgb, &render).unwrap();
    let ssim_b = ssim(&gt_rgb, &render, W, H, 3).unwrap();
    // Scene c: no label images; scores as recorded.
    write_scene(
        &root,
        "scene_c",
        r#"{"scene":"scene_c","psnr":26.0,"ssim":null,"fg_ari":0.5,"ari_a":0.6,"fg_ami":0.4,
            "ami_a":0.45,"miou":0.3}"#,
        &[],
    );

    let out = eval().arg("run").arg(&root).arg("--json").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let on_disk: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(v, on_disk);
    assert_eq!(v["average_method"], "arithmetic");
    assert_eq!(
        v["columns"],
        serde_json::json!(["fg_ari", "ari_a", "fg_ami", "ami_a", "miou", "psnr", "ssim", "fps"])
    );

    // Per-scene scores: the mean over views of the library's scores.
    let opts = LabelOptions::default();
    let ma: Vec<_> = a
        .iter()
        .map(|x| label_metrics(&x.gt, &x.pred, &opts).unwrap())
        .collect();
    let mb: Vec<_> = b
        .iter()
        .map(|x| label_metrics(&x.gt, &x.pred, &opts).unwrap())
        .collect();
    let scenes = v["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 3);
    assert_eq!(scenes[0]["scene"], "scene_a");
    assert_eq!(scenes[0]["source"], "labels+run.json");
    assert_eq!(scenes[1]["source"], "labels+images");
    assert_eq!(scenes[1]["image_views"], 1);
    assert!((num(&scenes[1]["psnr"]).unwrap() - psnr_b).abs() < 1e-12);
    assert!((num(&scenes[1]["ssim"]).unwrap() - ssim_b).abs() < 1e-15);
    assert_eq!(scenes[0]["views"], 2);
    let fg_a = (ma[0].fg_ari.unwrap() + ma[1].fg_ari.unwrap()) / 2.0;
    assert!((num(&scenes[0]["fg_ari"]).unwrap() - fg_a).abs() < 1e-15);
    let ami_a = (ma[0].ami_a + ma[1].ami_a) / 2.0;
    assert!((num(&scenes[0]["ami_a"]).unwrap() - ami_a).abs() < 1e-15);
    // Scene b's second view has no foreground: its FG scores come from the first view only.
    assert!(mb[1].fg_ari.is_none());
    assert!((num(&scenes[1]["fg_ari"]).unwrap() - mb[0].fg_ari.unwrap()).abs() < 1e-15);
    assert!((num(&scenes[1]["miou"]).unwrap() - mb[0].miou.unwrap()).abs() < 1e-15);
    assert_eq!(scenes[2]["source"], "run.json");
    assert_eq!(scenes[2]["fg_ari"], 0.5);
    assert!(scenes[2]["ssim"].is_null());
    assert!(scenes[0]["fps"].is_null());

    // Aggregate: mean and population std over the scenes that define a score.
    let agg = &v["aggregate"];
    let fg = [fg_a, mb[0].fg_ari.unwrap(), 0.5];
    let mean = fg.iter().sum::<f64>() / 3.0;
    let std = (fg.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
    assert!((num(&agg["fg_ari"]["mean"]).unwrap() - mean).abs() < 1e-15);
    assert!((num(&agg["fg_ari"]["std"]).unwrap() - std).abs() < 1e-15);
    assert!((num(&agg["psnr"]["mean"]).unwrap() - (30.0 + psnr_b + 26.0) / 3.0).abs() < 1e-12);
    assert_eq!(agg["ssim"]["count"], 2);
    assert!(agg["fps"].is_null());
    assert!(
        v["fps_measured_on"].is_null(),
        "FPS is only measured when asked"
    );

    // Cross-scene identity: the same confusion built directly.
    let mut c = IdentityConfusion::new();
    let classes_a = |i: u16| match i {
        1 => Some(0),
        2 => Some(3),
        _ => None,
    };
    for x in &a {
        c.add_view(x.gt.iter().map(|&i| classes_a(i)), &x.pred);
    }
    for x in &b {
        c.add_view(x.gt.iter().map(|&i| (i == 1).then_some(3)), &x.pred);
    }
    let s = c.scores().unwrap();
    let id = &v["identity"];
    assert_eq!(id["scenes"], 2);
    assert_eq!(id["scores"]["pixels"], s.pixels);
    assert!((num(&id["scores"]["purity"]).unwrap() - s.purity).abs() < 1e-15);
    assert!((num(&id["scores"]["nmi"]).unwrap() - s.nmi).abs() < 1e-15);
    // Five objects over the views, each matched to the segment of its class's code.
    assert_eq!(id["objects"], 5);
    assert_eq!(id["identification_accuracy"], 1.0);
    assert_eq!(id["class_to_code"]["0"], "c4");
    assert_eq!(id["class_to_code"]["3"], "c1");
    let (classes, codes, _) = c.matrix();
    assert_eq!(classes, vec![0, 3]);
    assert_eq!(codes, vec![0, 2, 5]);

    // Files: tables in the paper's column order, the heat map and the figure.
    let md = std::fs::read_to_string(root.join("metrics.md")).unwrap();
    assert!(
        md.contains("| FG-ARI | ARI-A | FG-AMI | AMI-A | mIoU | PSNR | SSIM | FPS |"),
        "{md}"
    );
    assert!(md.contains("mean ± std"));
    let csv = std::fs::read_to_string(root.join("metrics.csv")).unwrap();
    assert_eq!(
        csv.lines().next().unwrap(),
        "scene,views,source,fg_ari,ari_a,fg_ami,ami_a,miou,psnr,ssim,fps"
    );
    assert_eq!(csv.lines().count(), 1 + 3 + 2);
    let idmd = std::fs::read_to_string(root.join("identity.md")).unwrap();
    assert!(
        idmd.contains("| class | matched | bg | c1 | c4 |"),
        "{idmd}"
    );
    let heat = read_image(&root.join("identity_heatmap.png")).unwrap();
    assert_eq!((heat.width, heat.height), (6 + 1 + 3 * 16, 6 + 1 + 2 * 16));
    let fig = read_image(&root.join("identity_figure.png")).unwrap();
    // Two scenes with instance classes, 20×12 views enlarged 10× (to ≥ 128 px high).
    assert_eq!((fig.width, fig.height), (2 * 200 + 3 * 4, 2 * 120 + 3 * 4));
    // The same object class has the same colour in both scenes' GT panels: class 3 is
    // instance 2 in scene a (pixel (12, 4)) and instance 1 in scene b (pixel (6, 5)).
    let px = |x: usize, y: usize| {
        let o = (y * fig.width as usize + x) * 3;
        [fig.data[o], fig.data[o + 1], fig.data[o + 2]]
    };
    let in_a = px(4 + 12 * 10 + 5, 4 + 4 * 10 + 5);
    let in_b = px(4 + 200 + 4 + 6 * 10 + 5, 4 + 5 * 10 + 5);
    assert_eq!(in_a, in_b);
    assert_ne!(in_a, [0, 0, 0]);
    // ...and the prediction below shows code 1 in that colour.
    let pred_a = px(4 + 12 * 10 + 5, 4 + 120 + 4 + 4 * 10 + 5);
    assert_eq!(pred_a, in_a);
    assert_eq!(
        pred_a,
        sago_tools::palette(1),
        "the fixed identity palette, code 1"
    );

    // A scene directory alone is a run of one scene.
    let out = eval()
        .arg("run")
        .arg(root.join("scene_c"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(root.join("scene_c/metrics.md").is_file());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn run_errors_name_the_file() {
    let root = fresh_dir("bad");
    let out = eval().arg("run").arg(&root).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no scene found"));

    std::fs::create_dir_all(root.join("s/labels")).unwrap();
    std::fs::write(root.join("s/run.json"), r#"{"scene": "s"}"#).unwrap();
    write_u8(&root.join("s/labels/v.gt.png"), 2, 2, &[0, 1, 1, 0]);
    let out = eval().arg("run").arg(&root).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("v.gt.png") && err.contains("v.pred.png"),
        "{err}"
    );

    std::fs::write(root.join("s/run.json"), r#"{"scene": 3}"#).unwrap();
    let out = eval().arg("run").arg(&root).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("run.json"));

    let out = eval()
        .arg("run")
        .arg(&root)
        .arg("--measure-fps")
        .output()
        .unwrap();
    assert!(!out.status.success());
    // The broken run.json is reported before any rendering is attempted.
    assert!(String::from_utf8_lossy(&out.stderr).contains("run.json"));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn bench_runs() {
    let out = eval()
        .args(["bench", "--size", "16", "--reps", "3", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(num(&v["label_metrics_us"]["mean"]).unwrap() > 0.0);
    assert!(v["machine"].as_str().is_some());
}

/// `run --measure-fps` renders RGB + features + IDs of every view on the device and
/// reports frames per second per scene; a scene without a point cloud is an error naming it.
#[test]
fn run_measures_fps_on_the_device() {
    use sago_engine::raster::GaussiansHost;
    let root = fresh_dir("fps");
    let dir = root.join("scene0");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("run.json"), r#"{"scene": "scene0", "psnr": 30.0}"#).unwrap();
    let g = GaussiansHost {
        means: vec![[0.0, 0.0, 0.0], [0.3, 0.2, 0.1]],
        log_scales: vec![[-1.5; 3]; 2],
        quats: vec![[1.0, 0.0, 0.0, 0.0]; 2],
        opacity_logits: vec![3.0, 2.0],
        sh_degree: 0,
        sh: vec![1.0, 0.0, -1.0, 0.0, 1.0, 0.0],
        channels: 2,
        features: vec![1.0, 0.0, 0.0, 1.0],
    };
    sago_tools::ply::write_ply(&dir.join("point_cloud.ply"), &g).unwrap();
    sago_tools::npy::write_f32(&dir.join("codebook.npy"), &[2, 2], &[1.0, 0.0, 0.0, 1.0]).unwrap();
    std::fs::write(
        dir.join("transforms.json"),
        r#"{"camera_angle_x": 0.8, "w": 32, "h": 24, "frames": [
            {"file_path": "a", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]},
            {"file_path": "b", "transform_matrix": [[1,0,0,0.2],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}"#,
    )
    .unwrap();
    let out = eval()
        .args(["run", root.to_str().unwrap(), "--measure-fps", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let fps = num(&v["scenes"][0]["fps"]).expect("fps measured");
    assert!(fps > 0.0 && fps.is_finite(), "fps {fps}");
    assert!(v["fps_measured_on"].is_string());
    std::fs::remove_file(dir.join("point_cloud.ply")).unwrap();
    let out = eval()
        .args(["run", root.to_str().unwrap(), "--measure-fps"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("point_cloud.ply"));
    std::fs::remove_dir_all(&root).ok();
}
