//! The NeRF / instant-ngp importer, on fixtures built here and on the real fox capture.

mod common;

use std::path::Path;

use common::{shared_data, temp_dir};
use sago_datasets::image_io::{distort, write_png};
use sago_datasets::import::{nerf, ImportOptions};
use sago_datasets::{Error, Masks, SceneFile};

/// Projects a world point with a stored camera: (u, v, z).
fn project(c: &sago_datasets::Camera, p: [f32; 3]) -> (f32, f32, f32) {
    let m = &c.world_to_camera;
    let x: Vec<f32> = (0..3)
        .map(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
        .collect();
    (c.fx * x[0] / x[2] + c.cx, c.fy * x[1] / x[2] + c.cy, x[2])
}

fn write_transforms(dir: &Path, json: serde_json::Value) {
    std::fs::write(
        dir.join("transforms.json"),
        serde_json::to_vec_pretty(&json).unwrap(),
    )
    .unwrap();
}

#[test]
fn opengl_poses_become_opencv_world_to_camera_and_alpha_becomes_masks() {
    let dir = temp_dir("nerf_basic");
    std::fs::create_dir_all(dir.join("train")).unwrap();
    let (w, h) = (16u32, 12u32);
    // RGBA: left half opaque red, right half transparent.
    let mut rgba = Vec::new();
    for _ in 0..h {
        for j in 0..w {
            rgba.extend_from_slice(if j < w / 2 {
                &[200, 10, 10, 255]
            } else {
                &[90, 90, 90, 0]
            });
        }
    }
    for i in 0..2 {
        write_png(&dir.join(format!("train/r_{i}.png")), w, h, 4, &rgba).unwrap();
    }
    // Frame 0: GL camera at (0, 0, 5), identity rotation (looks along −z, +y up).
    // Frame 1: rotated 90° about world z, at (5, 0, 0)... expressed as a GL c2w.
    let angle = 0.9f64;
    write_transforms(
        &dir,
        serde_json::json!({
            "camera_angle_x": angle,
            "frames": [
                {"file_path": "./train/r_0", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,5],[0,0,0,1]]},
                {"file_path": "./train/r_1", "transform_matrix": [[0,0,1,5],[1,0,0,0],[0,1,0,0],[0,0,0,1]]}
            ]
        }),
    );
    let (scene, report) = nerf::import(&dir, &ImportOptions::default()).unwrap();
    assert_eq!(report.frames_imported, 2);
    assert_eq!((scene.width, scene.height), (16, 12));
    let c = &scene.cameras[0];
    let fx = 0.5 * 16.0 / (0.5 * angle).tan();
    assert!((c.fx as f64 - fx).abs() < 1e-4 && c.fy == c.fx);
    assert_eq!((c.cx, c.cy), (8.0, 6.0));
    // World +x is image right, world +y is image up, the origin is 5 units ahead.
    let (u, v, z) = project(c, [1.0, 0.5, 0.0]);
    assert!(
        (z - 5.0).abs() < 1e-5
            && (u - (8.0 + c.fx / 5.0)).abs() < 1e-4
            && (v - (6.0 - 0.5 * c.fy / 5.0)).abs() < 1e-4
    );
    let centre = scene.cameras[1].center();
    assert!((centre[0] - 5.0).abs() < 1e-5 && centre[1].abs() < 1e-5);
    let (_, _, z1) = project(&scene.cameras[1], [0.0, 0.0, 0.0]);
    assert!(
        (z1 - 5.0).abs() < 1e-5,
        "frame 1 looks at the origin: z = {z1}"
    );
    // Alpha → masks; RGB composited over black.
    let Some(Masks::U8(m)) = &scene.masks else {
        panic!("masks from alpha expected")
    };
    assert_eq!(&m[..16], &[1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0]);
    assert_eq!(&scene.images[..3], &[200, 10, 10]);
    assert_eq!(&scene.images[3 * 15..3 * 16], &[0, 0, 0]);
    let out = dir.join("out.sago");
    sago_datasets::write_scene(&out, &scene).unwrap();
    assert_eq!(SceneFile::open(&out).unwrap().num_views(), 2);
}

#[test]
fn missing_frames_are_named_and_can_be_skipped() {
    let dir = temp_dir("nerf_missing");
    write_png(&dir.join("a.png"), 4, 4, 3, &[50; 48]).unwrap();
    write_transforms(
        &dir,
        serde_json::json!({
            "fl_x": 4.0, "fl_y": 4.0, "cx": 2.0, "cy": 2.0, "w": 4, "h": 4,
            "frames": [
                {"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]},
                {"file_path": "gone_1.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]},
                {"file_path": "gone_2.jpg", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}
            ]
        }),
    );
    let err = nerf::import(&dir, &ImportOptions::default()).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(&err, Error::MissingFrames { missing, total: 3, .. } if missing == &["gone_1.png", "gone_2.jpg"])
    );
    assert!(
        msg.contains("gone_1.png, gone_2.jpg")
            && msg.contains("--skip-missing")
            && msg.contains("transforms.json"),
        "{msg}"
    );
    let opts = ImportOptions {
        skip_missing: true,
        ..Default::default()
    };
    let (scene, report) = nerf::import(&dir, &opts).unwrap();
    assert_eq!(scene.num_views(), 1);
    assert_eq!(report.skipped_missing, ["gone_1.png", "gone_2.jpg"]);
    assert!(scene.masks.is_none());
}

#[test]
fn bad_transforms_are_typed_errors() {
    let dir = temp_dir("nerf_bad");
    write_png(&dir.join("a.png"), 4, 4, 3, &[50; 48]).unwrap();
    let frame = |m: serde_json::Value| serde_json::json!({"camera_angle_x": 1.0, "frames": [{"file_path": "a.png", "transform_matrix": m}]});
    let cases = [
        (
            frame(serde_json::json!([
                [2, 0, 0, 0],
                [0, 1, 0, 0],
                [0, 0, 1, 3],
                [0, 0, 0, 1]
            ])),
            "orthonormal",
        ),
        (
            frame(serde_json::json!([
                [1, 0, 0, 0],
                [0, 1, 0, 0],
                [0, 0, -1, 3],
                [0, 0, 0, 1]
            ])),
            "det",
        ),
        (
            frame(serde_json::json!([
                [1, 0, 0, 0],
                [0, 1, 0, 0],
                [0, 0, 1, 3],
                [0, 0, 1, 1]
            ])),
            "last row",
        ),
        (
            frame(serde_json::json!([
                [1, 0, 0, 0],
                [0, 1, 0, 0],
                [0, 0, 1, 3]
            ])),
            "transforms.json",
        ),
        (
            serde_json::json!({"camera_angle_x": 1.0, "frames": []}),
            "at least one frame",
        ),
        (
            serde_json::json!({"frames": [{"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}),
            "camera_angle_x",
        ),
        (
            serde_json::json!({"camera_angle_x": 1.0, "w": 5, "h": 4, "frames": [{"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}),
            "5x4",
        ),
        (
            serde_json::json!({"camera_angle_x": -1.0, "frames": [{"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}),
            "positive",
        ),
    ];
    for (json, needle) in cases {
        write_transforms(&dir, json);
        let msg = nerf::import(&dir, &ImportOptions::default())
            .unwrap_err()
            .to_string();
        assert!(msg.contains(needle), "expected {needle:?} in {msg:?}");
    }
    std::fs::write(dir.join("transforms.json"), b"{ not json").unwrap();
    let msg = nerf::import(&dir, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("transforms.json") && msg.contains("line 1"),
        "{msg}"
    );
    std::fs::write(dir.join("broken.png"), b"\x89PNG\r\n\x1a\nnope").unwrap();
    write_transforms(
        &dir,
        serde_json::json!({"camera_angle_x": 1.0, "frames": [{"file_path": "broken.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}),
    );
    let msg = nerf::import(&dir, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("broken.png") && msg.contains("PNG"), "{msg}");
}

/// Inverse of the distortion model by fixed-point iteration (as OpenCV's undistortPoints).
fn undistort_point(xd: f64, yd: f64, k: [f64; 4]) -> (f64, f64) {
    let (mut x, mut y) = (xd, yd);
    for _ in 0..50 {
        let (dx, dy) = distort(x, y, k);
        x -= dx - xd;
        y -= dy - yd;
    }
    (x, y)
}

/// A distorted image of a known pattern comes out as the undistorted pattern.
#[test]
fn radial_tangential_undistortion() {
    let dir = temp_dir("nerf_distortion");
    let (w, h) = (96u32, 64u32);
    let (fx, fy, cx, cy) = (80.0, 82.0, 47.0, 33.0);
    let k = [-0.25, 0.08, 0.004, -0.003];
    let pattern = |x: f64, y: f64| 127.5 + 110.0 * (6.0 * x).sin() * (5.0 * y).cos();
    let mut img = Vec::new();
    for i in 0..h {
        for j in 0..w {
            let (xd, yd) = ((j as f64 + 0.5 - cx) / fx, (i as f64 + 0.5 - cy) / fy);
            let (x, y) = undistort_point(xd, yd, k);
            let g = pattern(x, y).round() as u8;
            img.extend_from_slice(&[g, g, g]);
        }
    }
    write_png(&dir.join("d.png"), w, h, 3, &img).unwrap();
    let tm = serde_json::json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3], [0, 0, 0, 1]]);
    let err_of = |dist: [f64; 4]| {
        write_transforms(
            &dir,
            serde_json::json!({
                "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h,
                "k1": dist[0], "k2": dist[1], "p1": dist[2], "p2": dist[3],
                "frames": [{"file_path": "d.png", "transform_matrix": tm}]
            }),
        );
        let (s, _) = nerf::import(&dir, &ImportOptions::default()).unwrap();
        let (mut sum, mut n) = (0.0, 0);
        // Compare away from the border, where the undistorted view can leave the source.
        for i in 8..h - 8 {
            for j in 12..w - 12 {
                let (x, y) = ((j as f64 + 0.5 - cx) / fx, (i as f64 + 0.5 - cy) / fy);
                sum += (s.images[3 * (i * w + j) as usize] as f64 - pattern(x, y)).abs();
                n += 1;
            }
        }
        sum / n as f64
    };
    let with = err_of(k);
    let without = err_of([0.0; 4]);
    // Bilinear resampling of a pattern with ~12 px period costs a few grey levels.
    assert!(with < 4.0, "mean error after undistortion {with:.2}");
    assert!(
        without > 3.0 * with,
        "ignoring distortion should be clearly worse: {without:.2} vs {with:.2}"
    );
}

#[test]
fn max_size_downscales_and_scales_intrinsics() {
    let dir = temp_dir("nerf_resize");
    write_png(&dir.join("a.png"), 40, 20, 3, &[80; 40 * 20 * 3]).unwrap();
    write_transforms(
        &dir,
        serde_json::json!({
            "fl_x": 30.0, "fl_y": 31.0, "cx": 19.0, "cy": 11.0,
            "frames": [{"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]
        }),
    );
    let opts = ImportOptions {
        max_size: Some(10),
        ..Default::default()
    };
    let (s, r) = nerf::import(&dir, &opts).unwrap();
    assert_eq!((s.width, s.height), (10, 5));
    assert_eq!((r.source_size, r.output_size), ((40, 20), (10, 5)));
    let c = &s.cameras[0];
    assert_eq!((c.fx, c.fy, c.cx, c.cy), (7.5, 7.75, 4.75, 2.75));
    assert!(s.images.iter().all(|&x| x == 80));
}

/// The real instant-ngp fox capture: 67 frames listed, 17 image files missing.
#[test]
fn fox_capture() {
    let Some(data) = shared_data() else {
        eprintln!("skipping fox_capture: ../shared/data is absent");
        return;
    };
    let fox = data.join("fox");
    let err = nerf::import(
        &fox,
        &ImportOptions {
            max_size: Some(64),
            ..Default::default()
        },
    )
    .unwrap_err();
    let Error::MissingFrames { missing, total, .. } = &err else {
        panic!("expected MissingFrames, got {err}")
    };
    assert_eq!((*total, missing.len()), (67, 17));
    assert!(missing
        .iter()
        .all(|m| m.starts_with("images/") && m.ends_with(".jpg")));
    eprintln!("fox: missing frames reported: {}", missing.join(", "));
    let t = std::time::Instant::now();
    let opts = ImportOptions {
        max_size: Some(64),
        skip_missing: true,
        ..Default::default()
    };
    let (scene, report) = nerf::import(&fox, &opts).unwrap();
    eprintln!(
        "fox: imported {} frames at 64 px in {:.2?}",
        report.frames_imported,
        t.elapsed()
    );
    assert_eq!(scene.num_views(), 50);
    assert_eq!((scene.width, scene.height), (36, 64));
    assert_eq!(report.source_size, (1080, 1920));
    let c = &scene.cameras[0];
    assert!((c.fx - 1375.52 * 36.0 / 1080.0).abs() < 1e-3 && (c.cy - 965.268 / 30.0).abs() < 1e-3);
    // Every camera looks at the fox: the centre of the cameras' bounding box projects in front.
    let centres: Vec<[f32; 3]> = scene.cameras.iter().map(|c| c.center()).collect();
    let mean = (0..3)
        .map(|k| centres.iter().map(|c| c[k]).sum::<f32>() / 50.0)
        .collect::<Vec<_>>();
    let facing = scene
        .cameras
        .iter()
        .filter(|c| project(c, [mean[0], mean[1], mean[2]]).2 > 0.0)
        .count();
    assert!(
        facing >= 45,
        "{facing} of 50 cameras face the middle of the rig"
    );
    // Images are real photos, not black.
    let mean_px = scene.images.iter().map(|&x| x as f64).sum::<f64>() / scene.images.len() as f64;
    assert!(mean_px > 30.0 && mean_px < 230.0, "{mean_px}");
    let dir = temp_dir("fox");
    sago_datasets::write_scene(&dir.join("fox.sago"), &scene).unwrap();
    assert!(SceneFile::open(dir.join("fox.sago")).is_ok());
}

/// NeRF-synthetic folders have one transforms file per split.
#[test]
fn nerf_synthetic_split_files() {
    let dir = temp_dir("nerf_splits");
    write_png(&dir.join("a.png"), 4, 4, 3, &[50; 48]).unwrap();
    write_png(&dir.join("b.png"), 4, 4, 3, &[60; 48]).unwrap();
    let t = |f: &str| serde_json::json!({"camera_angle_x": 0.7, "frames": [{"file_path": f, "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]});
    let msg = nerf::import(&dir, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("transforms_train.json"), "{msg}");
    std::fs::write(
        dir.join("transforms_train.json"),
        serde_json::to_vec(&t("a.png")).unwrap(),
    )
    .unwrap();
    std::fs::write(
        dir.join("transforms_test.json"),
        serde_json::to_vec(&t("b.png")).unwrap(),
    )
    .unwrap();
    let (train, _) = nerf::import(&dir, &ImportOptions::default()).unwrap();
    assert_eq!(train.images[0], 50);
    let (test, _) =
        nerf::import(&dir.join("transforms_test.json"), &ImportOptions::default()).unwrap();
    assert_eq!(test.images[0], 60);
    assert_eq!(test.name, "nerf_splits");
}
