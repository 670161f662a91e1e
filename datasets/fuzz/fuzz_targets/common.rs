//! What every container target checks on an accepted file: every accessor works, and a sound
//! scene re-encodes into a file that is accepted again and reads back the same.
use sago_datasets::container::encode_scene;
use sago_datasets::{ReadOptions, SceneFile};

pub fn exercise(f: &SceneFile) {
    for v in 0..f.num_views() {
        let _ = f.camera(v);
        let _ = f.image(v);
        if let Some(m) = f.mask(v) {
            let _ = m.bytes();
        }
        let _ = f.depth(v);
        let _ = f.features_view(v);
    }
    let _ = f.points();
    let _ = f.supervision();
    let _ = f.features();
    // Files opened without verification may hold bad contents; only sound ones must re-encode.
    if !f.check_all().is_empty() {
        return;
    }
    let scene = f.to_scene();
    let bytes = encode_scene("re-encoded".as_ref(), &scene).expect("an accepted scene re-encodes");
    let again = SceneFile::from_bytes("re-encoded", &bytes, ReadOptions::default())
        .expect("a re-encoded scene is accepted");
    assert_eq!(again.to_scene(), scene);
}
