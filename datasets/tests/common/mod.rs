//! Fixtures shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use sago_datasets::geom::look_at;
use sago_datasets::{Camera, Features, Masks, Points, Scene, Supervision};

/// A fresh, empty folder under the target directory for one test.
pub fn temp_dir(name: &str) -> PathBuf {
    let base = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("sago-datasets-tests")
        .join(name);
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    base
}

/// The shared reference data folder (`../shared/data` next to the repository), if present.
pub fn shared_data() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    if p.is_dir() {
        Some(p)
    } else {
        None
    }
}

/// A small scene with every optional section: 3 views of 6×5, u16 masks with 2 instances,
/// depth, 10 points, supervision with K = 2, C = 3, D = 4, features on a 2×3 grid with 4
/// channels.
pub fn full_scene() -> Scene {
    let (w, h, v) = (6u32, 5u32, 3usize);
    let px = (w * h) as usize;
    let mut s = Scene::new("fixture", w, h);
    for i in 0..v {
        let a = i as f64 * 2.0;
        let eye = [3.0 * a.cos(), 3.0 * a.sin(), 1.5];
        s.cameras.push(Camera {
            fx: 5.0 + i as f32,
            fy: 5.5,
            cx: 3.0,
            cy: 2.5,
            world_to_camera: look_at(eye, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        });
    }
    s.images = (0..v * px * 3).map(|i| (i * 7 % 251) as u8).collect();
    s.masks = Some(Masks::U16((0..v * px).map(|i| (i % 3) as u16).collect()));
    s.instance_classes = vec![4, 1];
    s.instance_names = vec!["mug".into(), "ball".into()];
    s.num_classes = Some(5);
    s.depth = Some((0..v * px).map(|i| i as f32 * 0.25).collect());
    s.points = Some(Points {
        xyz: (0..10).map(|i| [i as f32, -(i as f32), 0.5]).collect(),
        rgb: (0..10)
            .map(|i| [i as u8, 2 * i as u8, 3 * i as u8])
            .collect(),
    });
    s.supervision = Some(Supervision {
        k: 2,
        c: 3,
        d: 4,
        producer: "test-model".into(),
        masks: (0..v * 2 * px).map(|i| (i % 256) as u8).collect(),
        logits: (0..v * 2 * 3).map(|i| i as f32 - 4.0).collect(),
        codebook: (0..12).map(|i| i as f32 * 0.1).collect(),
    });
    s.features = Some(Features {
        backbone: "test-backbone layer 3 @ 24px".into(),
        grid_h: 2,
        grid_w: 3,
        channels: 4,
        // Assorted finite f16 bit patterns of both signs (bit 14 clear: never inf / NaN).
        data: (0..v * 2 * 3 * 4)
            .map(|i| (i * 291) as u16 & 0xbfff)
            .collect(),
    });
    s
}

/// Only the required sections: 2 views of 4×3.
pub fn minimal_scene() -> Scene {
    let mut s = full_scene();
    s.width = 4;
    s.height = 3;
    s.cameras.truncate(2);
    s.images = vec![9; 2 * 4 * 3 * 3];
    s.masks = None;
    s.instance_classes.clear();
    s.instance_names.clear();
    s.depth = None;
    s.points = None;
    s.supervision = None;
    s.features = None;
    s
}
