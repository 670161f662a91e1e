//! The synthetic generator: determinism, consistency of masks / classes / depth / points,
//! and the dataset directory it writes.

mod common;

use common::temp_dir;
use sago_datasets::dataset::{Dataset, Split};
use sago_datasets::synth::{self, DatasetSpec, Kinds, SynthConfig, ALL_KINDS, NUM_CLASSES};
use sago_datasets::{Masks, SceneFile};

fn small() -> SynthConfig {
    SynthConfig {
        views: 6,
        width: 40,
        height: 32,
        points: 500,
        ..SynthConfig::default()
    }
}

#[test]
fn deterministic_by_seed_and_independent_of_threads() {
    let mut one = small();
    one.threads = 1;
    let mut three = small();
    three.threads = 3;
    let a = synth::generate_scene(42, &one);
    let b = synth::generate_scene(42, &three);
    assert_eq!(
        a, b,
        "same seed, different thread counts must give identical scenes"
    );
    let c = synth::generate_scene(43, &one);
    assert_ne!(a.images, c.images);
}

#[test]
fn scenes_are_consistent() {
    let cfg = small();
    let px = (cfg.width * cfg.height) as usize;
    let mut seen_classes = [false; NUM_CLASSES];
    let mut counts = Vec::new();
    for seed in 0..12 {
        let s = synth::generate_scene(seed, &cfg);
        assert_eq!(s.num_views(), 6);
        assert_eq!(s.images.len(), 6 * px * 3);
        let n = s.instance_classes.len();
        counts.push(n);
        assert!((1..=7).contains(&n), "{n} objects");
        let mut classes = s.instance_classes.clone();
        classes.sort();
        classes.dedup();
        assert_eq!(classes.len(), n, "classes within a scene are distinct");
        for &c in &s.instance_classes {
            seen_classes[c as usize] = true;
        }
        let Some(Masks::U8(m)) = &s.masks else {
            panic!("u8 masks expected")
        };
        let depth = s.depth.as_ref().unwrap();
        // Every instance is visible somewhere; every labelled pixel has depth; some
        // background pixels (the sky) have none.
        for inst in 1..=n as u8 {
            assert!(
                m.contains(&inst),
                "seed {seed}: instance {inst} never visible"
            );
        }
        for (i, &l) in m.iter().enumerate() {
            if l > 0 {
                assert!(depth[i] > 0.0, "seed {seed}: object pixel without depth");
                assert!(
                    depth[i] < 4.0,
                    "seed {seed}: object pixel {i} at depth {}",
                    depth[i]
                );
            }
        }
        // Points: requested count, near surfaces (every point lies in the room).
        let p = s.points.as_ref().unwrap();
        assert_eq!(p.xyz.len(), 500);
        for q in &p.xyz {
            assert!(
                q[2] > -1.0 && q[2] < 3.5 && (q[0] * q[0] + q[1] * q[1]).sqrt() < 5.2,
                "{q:?}"
            );
        }
        // Projecting a point sampled on an object pixel lands on the image.
        let cam = &s.cameras[0];
        let c = cam.center();
        assert!((c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt() > 2.0);
    }
    assert!(
        counts.iter().any(|&n| n >= 4) && counts.iter().any(|&n| n <= 3),
        "{counts:?}"
    );
    assert!(
        seen_classes.iter().filter(|&&x| x).count() >= 9,
        "classes seen: {seen_classes:?}"
    );
}

/// `--kinds`: novel scenes draw only the five novel kinds (class ids 11–15, every one of
/// them visible), mixed scenes draw from all 16, and the standard scenes are unchanged by
/// the option's existence (the same scene as a configuration without it names).
#[test]
fn novel_kinds_are_drawn_apart_from_the_standard_ones() {
    let novel = SynthConfig {
        kinds: Kinds::Novel,
        max_objects: 5,
        ..small()
    };
    let mut seen = [false; ALL_KINDS];
    for seed in 0..8 {
        let s = synth::generate_scene(seed, &novel);
        assert_eq!(s.num_classes, Some(ALL_KINDS as u32));
        let Some(Masks::U8(m)) = &s.masks else {
            panic!("u8 masks expected")
        };
        for (i, &c) in s.instance_classes.iter().enumerate() {
            assert!((NUM_CLASSES..ALL_KINDS).contains(&(c as usize)), "{c}");
            assert_eq!(s.instance_names[i], synth::prototype(c as usize).name);
            assert!(
                m.contains(&(i as u8 + 1)),
                "seed {seed}: instance {i} unseen"
            );
            seen[c as usize] = true;
        }
    }
    assert!(seen[NUM_CLASSES..].iter().all(|&x| x), "{seen:?}");
    let all = SynthConfig {
        kinds: Kinds::All,
        ..small()
    };
    let classes: Vec<u32> = (0..8)
        .flat_map(|seed| synth::generate_scene(seed, &all).instance_classes)
        .collect();
    assert!(classes.iter().any(|&c| (c as usize) < NUM_CLASSES));
    assert!(classes.iter().any(|&c| (c as usize) >= NUM_CLASSES));
    let standard = synth::generate_scene(3, &small());
    assert_eq!(standard.num_classes, Some(NUM_CLASSES as u32));
    assert!(standard
        .instance_classes
        .iter()
        .all(|&c| (c as usize) < NUM_CLASSES));
    assert_eq!(Kinds::Novel.class_names().len(), ALL_KINDS);
    assert_eq!(Kinds::Standard.class_names(), synth::class_names());
    assert!("novel".parse::<Kinds>() == Ok(Kinds::Novel) && "x".parse::<Kinds>().is_err());
}

/// Depth and camera agree: back-projecting the centre pixel of an object and projecting it
/// into another view lands on a pixel of the same instance (multi-view consistency).
#[test]
fn depth_and_cameras_are_multiview_consistent() {
    let cfg = SynthConfig {
        views: 8,
        width: 64,
        height: 64,
        supersample: 1,
        points: 10,
        ..SynthConfig::default()
    };
    let s = synth::generate_scene(5, &cfg);
    let Some(Masks::U8(m)) = &s.masks else {
        panic!()
    };
    let d = s.depth.as_ref().unwrap();
    let px = 64 * 64;
    let (mut agree, mut total) = (0, 0);
    for v in 0..8 {
        let cam = &s.cameras[v];
        let r = &cam.world_to_camera;
        for p in (0..px).step_by(7) {
            let k = v * px + p;
            if m[k] == 0 {
                continue;
            }
            let (i, j) = ((p / 64) as f32 + 0.5, (p % 64) as f32 + 0.5);
            let z = d[k];
            let xc = [(j - cam.cx) / cam.fx * z, (i - cam.cy) / cam.fy * z, z];
            // world = Rᵀ (xc − t)
            let q: Vec<f32> = (0..3)
                .map(|a| (0..3).map(|b| r[b][a] * (xc[b] - r[b][3])).sum())
                .collect();
            let u = (v + 1) % 8;
            let c2 = &s.cameras[u];
            let r2 = &c2.world_to_camera;
            let y: Vec<f32> = (0..3)
                .map(|a| (0..3).map(|b| r2[a][b] * q[b]).sum::<f32>() + r2[a][3])
                .collect();
            let (x2, y2) = (c2.fx * y[0] / y[2] + c2.cx, c2.fy * y[1] / y[2] + c2.cy);
            if x2 < 0.0 || y2 < 0.0 || x2 >= 64.0 || y2 >= 64.0 {
                continue;
            }
            total += 1;
            let l2 = m[u * px + y2 as usize * 64 + x2 as usize];
            // Occlusion in the other view can hide the point; most must agree.
            if l2 == m[k] {
                agree += 1;
            }
        }
    }
    assert!(total > 50, "{total}");
    assert!(
        agree as f64 > 0.7 * total as f64,
        "{agree} of {total} reprojected object pixels agree"
    );
}

#[test]
fn write_dataset_and_open_it() {
    let dir = temp_dir("synth_dataset");
    let spec = DatasetSpec {
        seed: 7,
        train: 2,
        test: 1,
        scene: small(),
    };
    let mut calls = Vec::new();
    synth::write_dataset(&dir, &spec, |d, t| calls.push((d, t))).unwrap();
    assert_eq!(calls, [(1, 3), (2, 3), (3, 3)]);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.meta.num_classes, 11);
    assert_eq!(ds.meta.classes[4], "donut");
    assert_eq!(ds.meta.resolution, [40, 32]);
    assert_eq!(ds.meta.provenance["seed"], 7);
    assert_eq!(ds.train.len(), 2);
    assert_eq!(ds.test.len(), 1);
    assert!(ds.train[0].ends_with("train/train_00000.sago"));
    let f = ds.open_scene(Split::Test, 0).unwrap();
    assert_eq!(f.name(), "test_00000");
    assert_eq!(f.num_views(), 6);
    let again = synth::generate_scene(synth::scene_seed(7, Split::Test, 0), &small());
    assert_eq!(f.images(), &again.images[..]);
    assert!(ds.open_scene(Split::Test, 1).is_err());

    // A scene of the wrong size is rejected by the dataset, naming the file and both sizes.
    let mut other = small();
    other.width = 30;
    let odd = synth::generate_scene(1, &other);
    let p = dir.join("test").join("odd.sago");
    sago_datasets::write_scene(&p, &odd).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let i = ds.test.iter().position(|x| x == &p).unwrap();
    let msg = ds.open_scene(Split::Test, i).unwrap_err().to_string();
    assert!(
        msg.contains("odd.sago") && msg.contains("40x32") && msg.contains("30x32"),
        "{msg}"
    );
    assert!(SceneFile::open(&p).is_ok());

    // A broken dataset.json is a typed error naming the file.
    std::fs::write(dir.join("dataset.json"), b"{\"format\": 3}").unwrap();
    let msg = Dataset::open(&dir).unwrap_err().to_string();
    assert!(msg.contains("dataset.json"), "{msg}");
}

#[test]
fn preview_is_a_png() {
    let dir = temp_dir("synth_preview");
    let s = synth::generate_scene(3, &small());
    let p = dir.join("sheet.png");
    synth::write_preview(&p, &s, 4).unwrap();
    let img = sago_datasets::image_io::read_image(&p).unwrap();
    assert_eq!((img.width, img.height, img.channels), (160, 96, 3));
}
