//! Bytes as a transforms.json: parsing and pose checks never panic; accepted poses convert.
#![no_main]
use libfuzzer_sys::fuzz_target;
use sago_datasets::import::nerf;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("/nonexistent-fuzz-dir/transforms.json");
    if let Ok(frames) = nerf::parse_transforms(path, data) {
        for f in &frames {
            for (w, h) in [(1, 1), (640, 480), (16384, 16384)] {
                if let Ok(k) = f.intrinsics(path, w, h) {
                    let _ = (k.fx, k.fy, k.cx, k.cy);
                }
            }
            let m = f.world_to_camera();
            assert!(m.iter().flatten().all(|x| x.is_finite()) || f.center.iter().any(|c| c.abs() > 1e30));
        }
    }
});
