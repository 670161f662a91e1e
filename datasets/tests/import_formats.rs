//! COLMAP, Kubric and OCTScenes importers on fixtures built here; values are checked against
//! what the fixtures were built from.

mod common;

use std::path::Path;

use common::temp_dir;
use sago_datasets::container::UNKNOWN_CLASS;
use sago_datasets::dataset::{Dataset, Split};
use sago_datasets::geom::{self, look_at, mat_to_quat, M3};
use sago_datasets::image_io::write_png;
use sago_datasets::import::{add_to_dataset, colmap, kubric, octscenes, ImportOptions};
use sago_datasets::{Error, Masks};

fn image(w: u32, h: u32, seed: u8) -> Vec<u8> {
    (0..w * h * 3)
        .map(|i| (i as u8).wrapping_mul(3).wrapping_add(seed))
        .collect()
}

/// Three cameras around the origin as (name, qvec, tvec).
fn colmap_poses() -> Vec<(String, [f64; 4], [f64; 3])> {
    (0..3)
        .map(|i| {
            let a = i as f64 * 1.3;
            let m = look_at(
                [4.0 * a.cos(), 4.0 * a.sin(), 1.0],
                [0.0; 3],
                [0.0, 0.0, 1.0],
            );
            let r: M3 = std::array::from_fn(|i| std::array::from_fn(|j| m[i][j] as f64));
            (
                format!("img_{}.png", 2 - i),
                mat_to_quat(&r),
                [m[0][3] as f64, m[1][3] as f64, m[2][3] as f64],
            )
        })
        .collect()
}

const PARAMS: [f64; 8] = [10.0, 11.0, 6.0, 4.0, 0.0, 0.0, 0.0, 0.0];

fn write_colmap_bin(dir: &Path, model_id: i32, params: &[f64]) {
    let mut c = Vec::new();
    c.extend_from_slice(&1u64.to_le_bytes());
    c.extend_from_slice(&1i32.to_le_bytes());
    c.extend_from_slice(&model_id.to_le_bytes());
    c.extend_from_slice(&12u64.to_le_bytes());
    c.extend_from_slice(&8u64.to_le_bytes());
    for p in params {
        c.extend_from_slice(&p.to_le_bytes());
    }
    std::fs::write(dir.join("cameras.bin"), c).unwrap();
    let mut b = Vec::new();
    let poses = colmap_poses();
    b.extend_from_slice(&(poses.len() as u64).to_le_bytes());
    for (i, (name, q, t)) in poses.iter().enumerate() {
        b.extend_from_slice(&(i as i32 + 1).to_le_bytes());
        for x in q.iter().chain(t) {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.extend_from_slice(&1i32.to_le_bytes());
        b.extend_from_slice(name.as_bytes());
        b.push(0);
        b.extend_from_slice(&1u64.to_le_bytes());
        for x in [1.5f64, 2.5] {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.extend_from_slice(&(-1i64).to_le_bytes());
    }
    std::fs::write(dir.join("images.bin"), b).unwrap();
    let mut p = Vec::new();
    p.extend_from_slice(&4u64.to_le_bytes());
    for i in 0..4u64 {
        p.extend_from_slice(&(i + 1).to_le_bytes());
        for x in [i as f64, -(i as f64), 0.5] {
            p.extend_from_slice(&x.to_le_bytes());
        }
        p.extend_from_slice(&[10 * i as u8, 20, 30]);
        p.extend_from_slice(&0.1f64.to_le_bytes());
        p.extend_from_slice(&2u64.to_le_bytes());
        for x in [1i32, 0, 2, 0] {
            p.extend_from_slice(&x.to_le_bytes());
        }
    }
    std::fs::write(dir.join("points3D.bin"), p).unwrap();
}

fn write_colmap_txt(dir: &Path, model: &str, params: &[f64]) {
    let ps: Vec<String> = params.iter().map(|p| p.to_string()).collect();
    std::fs::write(
        dir.join("cameras.txt"),
        format!("# Camera list\n1 {model} 12 8 {}\n", ps.join(" ")),
    )
    .unwrap();
    let mut s = String::from("# Image list\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    for (i, (name, q, t)) in colmap_poses().iter().enumerate() {
        s += &format!(
            "{} {} {} {} {} {} {} {} 1 {name}\n",
            i + 1,
            q[0],
            q[1],
            q[2],
            q[3],
            t[0],
            t[1],
            t[2]
        );
        s += if i == 0 { "\n" } else { "1.5 2.5 -1\n" };
    }
    std::fs::write(dir.join("images.txt"), s).unwrap();
    let mut p = String::from("# 3D point list\n");
    for i in 0..4 {
        p += &format!("{} {} {} 0.5 {} 20 30 0.1 1 0 2 0\n", i + 1, i, -i, 10 * i);
    }
    std::fs::write(dir.join("points3D.txt"), p).unwrap();
}

fn check_colmap_scene(s: &sago_datasets::Scene) {
    assert_eq!(s.num_views(), 3);
    assert_eq!((s.width, s.height), (12, 8));
    // Sorted by name: img_0 is the last pose written.
    let poses = colmap_poses();
    for (v, (name, q, t)) in poses.iter().rev().enumerate() {
        assert_eq!(name, &format!("img_{v}.png"));
        let r = geom::quat_to_mat(*q);
        let m = &s.cameras[v].world_to_camera;
        for i in 0..3 {
            for j in 0..3 {
                assert!((m[i][j] as f64 - r[i][j]).abs() < 1e-6);
            }
            assert!((m[i][3] as f64 - t[i]).abs() < 1e-6);
        }
        assert_eq!(s.image(v), &image(12, 8, v as u8)[..]);
    }
    let c = &s.cameras[0];
    assert_eq!((c.fx, c.fy, c.cx, c.cy), (10.0, 11.0, 6.0, 4.0));
    let p = s.points.as_ref().unwrap();
    assert_eq!(
        p.xyz,
        [
            [0.0, 0.0, 0.5],
            [1.0, -1.0, 0.5],
            [2.0, -2.0, 0.5],
            [3.0, -3.0, 0.5]
        ]
    );
    assert_eq!(p.rgb[3], [30, 20, 30]);
}

fn colmap_fixture(name: &str) -> std::path::PathBuf {
    let root = temp_dir(name);
    std::fs::create_dir_all(root.join("sparse/0")).unwrap();
    std::fs::create_dir_all(root.join("images")).unwrap();
    for v in 0..3 {
        write_png(
            &root.join(format!("images/img_{v}.png")),
            12,
            8,
            3,
            &image(12, 8, v),
        )
        .unwrap();
    }
    root
}

#[test]
fn colmap_binary_and_text_models() {
    let root = colmap_fixture("colmap_bin");
    write_colmap_bin(&root.join("sparse/0"), 1, &PARAMS[..4]);
    let (s, _) = colmap::import(&root, None, &ImportOptions::default()).unwrap();
    check_colmap_scene(&s);

    let root = colmap_fixture("colmap_txt");
    write_colmap_txt(&root.join("sparse/0"), "PINHOLE", &PARAMS[..4]);
    let (t, _) = colmap::import(&root, None, &ImportOptions::default()).unwrap();
    check_colmap_scene(&t);
    // The text model holds the same values printed in decimal.
    assert_eq!(s.points, t.points);

    // OPENCV with zero distortion gives the same images; SIMPLE_RADIAL is accepted.
    write_colmap_txt(&root.join("sparse/0"), "OPENCV", &PARAMS);
    check_colmap_scene(
        &colmap::import(&root, None, &ImportOptions::default())
            .unwrap()
            .0,
    );
    write_colmap_txt(
        &root.join("sparse/0"),
        "SIMPLE_RADIAL",
        &[10.0, 6.0, 4.0, 0.01],
    );
    let (r, _) = colmap::import(&root, None, &ImportOptions::default()).unwrap();
    assert_eq!(r.cameras[0].fy, 10.0);
}

#[test]
fn colmap_bad_input() {
    let root = colmap_fixture("colmap_bad");
    let dir = root.join("sparse/0");
    write_colmap_txt(&dir, "FOV", &[10.0, 10.0, 6.0, 4.0, 0.1]);
    let msg = colmap::import(&root, None, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("cameras.txt") && msg.contains("camera 1") && msg.contains("FOV"),
        "{msg}"
    );
    write_colmap_txt(&dir, "PINHOLE", &[10.0, 11.0]);
    let msg = colmap::import(&root, None, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("4 parameters for PINHOLE"), "{msg}");
    std::fs::write(dir.join("cameras.txt"), "1 PINHOLE twelve 8 1 1 1 1\n").unwrap();
    let msg = colmap::import(&root, None, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("line 1") && msg.contains("WIDTH"), "{msg}");

    // Binary files cut at every length are errors, never panics.
    let bdir = temp_dir("colmap_bad_bin");
    write_colmap_bin(&bdir, 1, &PARAMS[..4]);
    for file in ["cameras.bin", "images.bin", "points3D.bin"] {
        let good = std::fs::read(bdir.join(file)).unwrap();
        for len in 0..good.len() {
            std::fs::write(bdir.join(file), &good[..len]).unwrap();
            let err = colmap::read_model(&bdir)
                .err()
                .unwrap_or_else(|| panic!("{file} cut to {len} bytes accepted"));
            assert!(err.to_string().contains(file), "{err}");
        }
        std::fs::write(bdir.join(file), &good).unwrap();
    }
    assert!(colmap::read_model(&bdir).is_ok());
    // A huge count does not allocate, it is reported as truncation.
    let mut huge = std::fs::read(bdir.join("points3D.bin")).unwrap();
    huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(bdir.join("points3D.bin"), huge).unwrap();
    assert!(matches!(
        colmap::read_model(&bdir),
        Err(Error::Truncated { .. })
    ));

    // Cameras of different sizes cannot share a scene.
    let two = "1 PINHOLE 12 8 10 11 6 4\n2 PINHOLE 24 16 10 11 6 4\n";
    std::fs::write(dir.join("cameras.txt"), two).unwrap();
    let imgs = std::fs::read_to_string(dir.join("images.txt")).unwrap();
    let mut lines: Vec<String> = imgs.lines().map(String::from).collect();
    let last = lines.iter().rposition(|l| l.contains("img_0.png")).unwrap();
    lines[last] = lines[last].replace(" 1 img_0.png", " 2 img_0.png");
    std::fs::write(dir.join("images.txt"), lines.join("\n") + "\n").unwrap();
    write_png(&root.join("images/img_0.png"), 24, 16, 3, &image(24, 16, 0)).unwrap();
    let msg = colmap::import(&root, None, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("all views of a scene share one size"), "{msg}");
    write_png(&root.join("images/img_0.png"), 12, 8, 3, &image(12, 8, 0)).unwrap();

    // Missing images are named.
    write_colmap_txt(&dir, "PINHOLE", &PARAMS[..4]);
    std::fs::remove_file(root.join("images/img_1.png")).unwrap();
    let err = colmap::import(&root, None, &ImportOptions::default()).unwrap_err();
    assert!(
        matches!(&err, Error::MissingFrames { missing, .. } if missing == &["img_1.png"]),
        "{err}"
    );
    let opts = ImportOptions {
        skip_missing: true,
        ..Default::default()
    };
    assert_eq!(colmap::import(&root, None, &opts).unwrap().0.num_views(), 2);
    // A non-unit quaternion is rejected naming the image.
    let s = std::fs::read_to_string(dir.join("images.txt"))
        .unwrap()
        .replacen("\n1 ", "\n1 7", 1);
    std::fs::write(dir.join("images.txt"), s).unwrap();
    let msg = colmap::import(&root, None, &opts).unwrap_err().to_string();
    assert!(
        msg.contains("images.txt") && msg.contains("image 1") && msg.contains("quaternion"),
        "{msg}"
    );
}

fn write_kubric(dir: &Path, assets: &[&str], seg_value: impl Fn(u32, u32, usize) -> u8) {
    let (w, h) = (10u32, 8u32);
    for f in 0..2 {
        let mut rgba = Vec::new();
        for i in 0..w * h {
            rgba.extend_from_slice(&[(i + f as u32 * 7) as u8, 100, 200, 255]);
        }
        write_png(&dir.join(format!("rgba_{f:05}.png")), w, h, 4, &rgba).unwrap();
        let seg: Vec<u8> = (0..h)
            .flat_map(|i| (0..w).map(move |j| (i, j)))
            .map(|(i, j)| seg_value(i, j, f))
            .collect();
        write_png(&dir.join(format!("segmentation_{f:05}.png")), w, h, 1, &seg).unwrap();
    }
    let meta = serde_json::json!({
        "metadata": {"width": w, "height": h, "num_frames": 2, "num_instances": assets.len()},
        "camera": {
            "focal_length": 35.0, "sensor_width": 32.0, "field_of_view": 0.85,
            "positions": [[0.0, 0.0, 5.0], [5.0, 0.0, 0.0]],
            // Frame 1: rotate the −z-looking camera by 90° about +y: it looks along −x.
            "quaternions": [[1.0, 0.0, 0.0, 0.0], [0.5f64.sqrt(), 0.0, 0.5f64.sqrt(), 0.0]]
        },
        "instances": assets.iter().map(|a| serde_json::json!({"asset_id": a, "mass": 1.0})).collect::<Vec<_>>()
    });
    std::fs::write(
        dir.join("metadata.json"),
        serde_json::to_vec(&meta).unwrap(),
    )
    .unwrap();
}

#[test]
fn kubric_scene_and_cross_scene_classes() {
    let a = temp_dir("kubric_a");
    write_kubric(&a, &["mug", "ball"], |i, j, _| {
        if j < 3 {
            0
        } else if i < 4 {
            1
        } else {
            2
        }
    });
    let (s, r) = kubric::import(&a, &ImportOptions::default()).unwrap();
    assert_eq!((r.frames_imported, s.width, s.height), (2, 10, 8));
    let c = &s.cameras[0];
    assert!((c.fx - 35.0 / 32.0 * 10.0).abs() < 1e-6 && c.fy == c.fx && (c.cx, c.cy) == (5.0, 4.0));
    // Frame 0: at (0, 0, 5) looking down: world origin straight ahead at depth 5, world +y up.
    let m = &c.world_to_camera;
    assert_eq!(m[2][3], 5.0);
    assert_eq!((m[0][0], m[1][1], m[2][2]), (1.0, -1.0, -1.0));
    // Frame 1: at (5, 0, 0) looking along −x at the origin.
    let m1 = &s.cameras[1].world_to_camera;
    assert!(
        (m1[2][3] - 5.0).abs() < 1e-5 && (m1[2][0] + 1.0).abs() < 1e-6,
        "{m1:?}"
    );
    assert_eq!(s.image(1)[..3], [7, 100, 200]);
    let Some(Masks::U8(mk)) = &s.masks else {
        panic!()
    };
    assert_eq!(&mk[..10], &[0, 0, 0, 1, 1, 1, 1, 1, 1, 1]);
    assert_eq!(mk[79], 2);
    assert_eq!(s.instance_names, ["mug", "ball"]);
    assert_eq!(s.instance_classes, [0, 1]);

    // Two scenes into one dataset: "ball" keeps its class id.
    let b = temp_dir("kubric_b");
    write_kubric(&b, &["ball", "shoe"], |_, j, _| (j % 3) as u8);
    let ds = temp_dir("kubric_dataset");
    let (mut s1, _) = kubric::import(&a, &ImportOptions::default()).unwrap();
    s1.name = "a".into();
    add_to_dataset(&ds, Split::Train, &mut s1, serde_json::json!({"src": "a"})).unwrap();
    let (mut s2, _) = kubric::import(&b, &ImportOptions::default()).unwrap();
    s2.name = "b".into();
    add_to_dataset(&ds, Split::Test, &mut s2, serde_json::json!({"src": "b"})).unwrap();
    let d = Dataset::open(&ds).unwrap();
    assert_eq!(d.meta.classes, ["mug", "ball", "shoe"]);
    assert_eq!(
        d.open_scene(Split::Test, 0)
            .unwrap()
            .instance_classes()
            .unwrap(),
        [1, 2]
    );
    assert_eq!(
        d.open_scene(Split::Train, 0)
            .unwrap()
            .instance_classes()
            .unwrap(),
        [0, 1]
    );
    assert_eq!(d.meta.provenance["imports"].as_array().unwrap().len(), 2);

    // --max-size halves the images and nearest-samples the labels.
    let (h, _) = kubric::import(
        &a,
        &ImportOptions {
            max_size: Some(5),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!((h.width, h.height), (5, 4));
    assert!((h.cameras[0].fx - 35.0 / 32.0 * 5.0).abs() < 1e-5);
    let Some(Masks::U8(hm)) = &h.masks else {
        panic!()
    };
    assert_eq!(&hm[..5], &[0, 1, 1, 1, 1]);
}

#[test]
fn kubric_bad_input() {
    let a = temp_dir("kubric_bad");
    write_kubric(&a, &["mug"], |_, j, _| if j == 9 { 3 } else { 0 });
    let msg = kubric::import(&a, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("segmentation_00000.png") && msg.contains("0..=1"),
        "{msg}"
    );
    write_kubric(&a, &["mug"], |_, _, _| 0);
    let meta = std::fs::read_to_string(a.join("metadata.json"))
        .unwrap()
        .replace("\"num_frames\":2", "\"num_frames\":3");
    std::fs::write(a.join("metadata.json"), meta).unwrap();
    let msg = kubric::import(&a, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("metadata.json") && msg.contains("3 entries each"),
        "{msg}"
    );
    write_kubric(&a, &["mug"], |_, _, _| 0);
    std::fs::remove_file(a.join("rgba_00001.png")).unwrap();
    let err = kubric::import(&a, &ImportOptions::default()).unwrap_err();
    assert!(
        matches!(&err, Error::MissingFrames { missing, .. } if missing == &["rgba_00001.png"]),
        "{err}"
    );
}

#[test]
fn octscenes_with_transforms_and_colmap_poses() {
    let root = temp_dir("octscenes");
    let imgs = root.join("images");
    std::fs::create_dir_all(imgs.join("segmentations")).unwrap();
    for (scene, frame) in [(7, 0), (7, 1), (7, 10), (8, 0)] {
        write_png(
            &imgs.join(format!("{scene}_{frame}.png")),
            12,
            8,
            3,
            &image(12, 8, frame as u8),
        )
        .unwrap();
        let seg: Vec<u8> = (0..96)
            .map(|i| {
                if i % 12 < 6 {
                    0
                } else {
                    1 + (frame % 2) as u8 * 2
                }
            })
            .collect();
        write_png(
            &imgs.join(format!("segmentations/{scene}_{frame}.png")),
            12,
            8,
            1,
            &seg,
        )
        .unwrap();
    }
    let frames: Vec<_> = [0, 1, 10]
        .iter()
        .map(|f| serde_json::json!({"file_path": format!("images/7_{f}"), "transform_matrix": [[1,0,0,*f as f64],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}))
        .collect();
    let tj = root.join("poses.json");
    std::fs::write(&tj, serde_json::to_vec(&serde_json::json!({"fl_x": 9.0, "fl_y": 9.0, "cx": 6.0, "cy": 4.0, "w": 12, "h": 8, "frames": frames})).unwrap()).unwrap();
    let (s, r) = octscenes::import(&imgs, "7", &tj, None, &ImportOptions::default()).unwrap();
    assert_eq!((s.num_views(), r.frames_listed), (3, 3));
    // Frames sorted by number: 0, 1, 10.
    assert_eq!(s.image(2), &image(12, 8, 10)[..]);
    assert!((s.cameras[2].center()[0] - 10.0).abs() < 1e-5);
    assert_eq!(s.instance_classes, [UNKNOWN_CLASS; 3]);
    let Some(Masks::U8(m)) = &s.masks else {
        panic!()
    };
    assert_eq!((m[5], m[6], m[96 + 6]), (0, 1, 3));

    // COLMAP poses (text model) whose names match the stems.
    let cdir = root.join("colmap");
    std::fs::create_dir_all(&cdir).unwrap();
    write_colmap_txt(&cdir, "PINHOLE", &PARAMS[..4]);
    let txt = std::fs::read_to_string(cdir.join("images.txt"))
        .unwrap()
        .replace("img_2.png", "7_0.png")
        .replace("img_1.png", "7_1.png")
        .replace("img_0.png", "7_10.png");
    std::fs::write(cdir.join("images.txt"), txt).unwrap();
    let (c, _) = octscenes::import(&imgs, "7", &cdir, None, &ImportOptions::default()).unwrap();
    assert_eq!(c.num_views(), 3);
    assert_eq!(c.cameras[0].fx, 10.0);

    // A frame without a pose is reported; --skip-missing imports the rest.
    write_png(&imgs.join("7_11.png"), 12, 8, 3, &image(12, 8, 11)).unwrap();
    let err = octscenes::import(&imgs, "7", &tj, None, &ImportOptions::default()).unwrap_err();
    assert!(err.to_string().contains("7_11 (no pose"), "{err}");
    let opts = ImportOptions {
        skip_missing: true,
        ..Default::default()
    };
    assert_eq!(
        octscenes::import(&imgs, "7", &tj, None, &opts)
            .unwrap()
            .0
            .num_views(),
        3
    );
    // A segmentation of the wrong size is named.
    write_png(&imgs.join("segmentations/7_1.png"), 6, 4, 1, &[0; 24]).unwrap();
    let msg = octscenes::import(&imgs, "7", &tj, None, &opts)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("7_1.png") && msg.contains("12x8"), "{msg}");
}

/// Kubric depth is the distance along each pixel's ray; the container holds z-depth.
#[test]
fn kubric_depth_becomes_z_depth() {
    let a = temp_dir("kubric_depth");
    write_kubric(&a, &["mug"], |_, _, _| 0);
    let (w, h) = (10u32, 8u32);
    let f = 35.0 / 32.0 * 10.0;
    // Frame 0 looks straight down at the table plane z = 0 from height 5: z-depth 5 everywhere.
    let range: Vec<f32> = (0..w * h)
        .map(|p| {
            let (x, y) = (
                ((p % w) as f64 + 0.5 - 5.0) / f,
                ((p / w) as f64 + 0.5 - 4.0) / f,
            );
            (5.0 * (x * x + y * y + 1.0).sqrt()) as f32
        })
        .collect();
    sago_datasets::image_io::write_depth_tiff(&a.join("depth_00000.tiff"), w, h, &range).unwrap();
    sago_datasets::image_io::write_depth_tiff(&a.join("depth_00001.tiff"), w, h, &vec![2.0; 80])
        .unwrap();
    let (s, _) = kubric::import(&a, &ImportOptions::default()).unwrap();
    let d = s.depth.as_ref().unwrap();
    assert!(
        d[..80].iter().all(|&z| (z - 5.0).abs() < 1e-4),
        "{:?}",
        &d[..10]
    );
    assert!(d[80..].iter().all(|&z| z <= 2.0 && z > 1.5));
    // Without every frame's depth, none is imported.
    std::fs::remove_file(a.join("depth_00001.tiff")).unwrap();
    assert!(kubric::import(&a, &ImportOptions::default())
        .unwrap()
        .0
        .depth
        .is_none());
    // A depth image of the wrong size is named.
    sago_datasets::image_io::write_depth_tiff(&a.join("depth_00001.tiff"), 5, 4, &[1.0; 20])
        .unwrap();
    let msg = kubric::import(&a, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("depth_00001.tiff") && msg.contains("10x8"),
        "{msg}"
    );
}
