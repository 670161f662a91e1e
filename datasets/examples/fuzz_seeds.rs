//! Writes seed inputs for the fuzz targets in `datasets/fuzz`: `fuzz_seeds DATASETS_FUZZ_DIR`.
use std::path::Path;

use sago_datasets::container::encode_scene;
use sago_datasets::synth::{generate_scene, SynthConfig};

fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "datasets/fuzz".into());
    let dir = Path::new(&dir);
    let c = dir.join("corpus/container");
    let cf = dir.join("corpus/container_fixup");
    let t = dir.join("corpus/transforms");
    for d in [&c, &cf, &t] {
        std::fs::create_dir_all(d).expect("create corpus folder");
    }
    let cfg = SynthConfig {
        views: 2,
        width: 8,
        height: 6,
        points: 5,
        ..SynthConfig::default()
    };
    for seed in 0..3 {
        let mut s = generate_scene(seed, &cfg);
        if seed == 1 {
            s.depth = None;
            s.points = None;
        }
        if seed == 2 {
            s.supervision = Some(sago_datasets::Supervision {
                k: 2,
                c: 3,
                d: 2,
                producer: "seed".into(),
                masks: vec![7; 2 * 2 * 48],
                logits: vec![0.5; 2 * 2 * 3],
                codebook: vec![1.0; 6],
            });
            s.features = Some(sago_datasets::Features {
                backbone: "seed-backbone".into(),
                grid_h: 2,
                grid_w: 3,
                channels: 2,
                data: vec![0x3c00; 2 * 2 * 3 * 2],
            });
        }
        let bytes = encode_scene(Path::new("seed"), &s).expect("encode");
        std::fs::write(c.join(format!("seed{seed}")), &bytes).expect("write");
        std::fs::write(cf.join(format!("seed{seed}")), &bytes).expect("write");
    }
    let json = r#"{"camera_angle_x": 0.69, "fl_x": 500, "k1": 0.01, "k2": -0.02, "p1": 0.001, "p2": 0.0,
      "w": 640, "h": 480, "frames": [{"file_path": "./train/r_0",
      "transform_matrix": [[1,0,0,0],[0,0,-1,-4],[0,1,0,0.5],[0,0,0,1]]},
      {"file_path": "b.png", "fl_y": 510, "transform_matrix": [[0,0,1,4],[1,0,0,0],[0,1,0,0],[0,0,0,1]]}]}"#;
    std::fs::write(t.join("seed0"), json).expect("write");
    println!("wrote seeds under {}", dir.display());
}
