//! sago-render end to end: a PLY written by the tools' own writer, cameras from a
//! transforms.json (OpenGL camera-to-world), PNG outputs checked for size and content.

use std::path::Path;
use std::process::Command;

use sago_engine::raster::GaussiansHost;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("sago-render-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn png_size_and_pixels(path: &Path) -> (u32, u32, Vec<u8>) {
    let img = sago_datasets::image_io::read_image(path).unwrap();
    (img.width, img.height, img.to_rgb())
}

fn one_gaussian_scene() -> GaussiansHost {
    // A bright red Gaussian at the origin with two identity channels, and a faint one.
    GaussiansHost {
        means: vec![[0.0, 0.0, 0.0], [0.5, 0.4, 0.0]],
        log_scales: vec![[-1.5; 3], [-2.5; 3]],
        quats: vec![[1.0, 0.0, 0.0, 0.0]; 2],
        opacity_logits: vec![4.0, 2.0],
        sh_degree: 0,
        sh: vec![1.5, -1.7, -1.7, -1.0, 1.0, -1.0],
        channels: 2,
        features: vec![1.0, 0.0, 0.0, 1.0],
    }
}

#[test]
fn renders_rgb_features_and_ids_from_transforms_json() {
    let dir = tmp("ok");
    let ply = dir.join("scene.ply");
    sago_tools::ply::write_ply(&ply, &one_gaussian_scene()).unwrap();
    sago_tools::npy::write_f32(&dir.join("codebook.npy"), &[2, 2], &[1.0, 0.0, 0.0, 1.0]).unwrap();
    // Camera 0 at z = 3 looking down -z (OpenGL), camera 1 at x = 3 looking down -x.
    let transforms = r#"{"camera_angle_x": 0.8, "w": 40, "h": 30, "frames": [
        {"file_path": "a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]},
        {"file_path": "b.png", "transform_matrix": [[0,0,1,3],[0,1,0,0],[-1,0,0,0],[0,0,0,1]]}]}"#;
    std::fs::write(dir.join("transforms.json"), transforms).unwrap();
    let out = dir.join("out");
    let st = Command::new(env!("CARGO_BIN_EXE_sago-render"))
        .args([
            "--ply",
            ply.to_str().unwrap(),
            "--cameras",
            dir.join("transforms.json").to_str().unwrap(),
        ])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--codebook",
            dir.join("codebook.npy").to_str().unwrap(),
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "sago-render failed: {}",
        String::from_utf8_lossy(&st.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    assert_eq!(summary["cameras"], 2);
    for i in 0..2 {
        for kind in ["rgb", "feat", "id"] {
            let (w, h, _) = png_size_and_pixels(&out.join(format!("{kind}_{i:04}.png")));
            assert_eq!((w, h), (40, 30), "{kind}_{i:04}.png");
        }
    }
    // The red Gaussian sits at the image centre of camera 0, and its id is code 0.
    let (w, _, rgb) = png_size_and_pixels(&out.join("rgb_0000.png"));
    let centre = (15 * w as usize + 20) * 3;
    assert!(
        rgb[centre] > 150 && rgb[centre + 1] < 60,
        "centre pixel {:?}",
        &rgb[centre..centre + 3]
    );
    let corner = &rgb[0..3];
    assert!(
        corner.iter().all(|&c| c < 10),
        "corner should be background: {corner:?}"
    );
    let (_, _, ids) = png_size_and_pixels(&out.join("id_0000.png"));
    assert_eq!(
        &ids[centre..centre + 3],
        &sago_tools::palette(0),
        "centre id colour"
    );
    assert_eq!(
        &ids[0..3],
        &sago_tools::palette(u32::MAX),
        "background id colour"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_inputs_fail_with_named_errors() {
    let dir = tmp("bad");
    let ply = dir.join("broken.ply");
    std::fs::write(
        &ply,
        b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n",
    )
    .unwrap();
    std::fs::write(dir.join("transforms.json"), r#"{"frames": []}"#).unwrap();
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_sago-render"))
            .args(args)
            .output()
            .unwrap()
    };
    let o = run(&[
        "--ply",
        ply.to_str().unwrap(),
        "--cameras",
        dir.join("transforms.json").to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("broken.ply") && err.contains("missing property"),
        "{err}"
    );
    let good = dir.join("good.ply");
    sago_tools::ply::write_ply(&good, &one_gaussian_scene()).unwrap();
    let o = run(&[
        "--ply",
        good.to_str().unwrap(),
        "--cameras",
        dir.join("nothing.json").to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("nothing.json"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}
