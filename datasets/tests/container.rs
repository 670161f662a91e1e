//! Round trips and bad input for the scene container.

mod common;

use std::path::Path;

use common::{full_scene, minimal_scene, temp_dir};
use sago_datasets::container::{encode_scene, ALIGN, HEADER_LEN, MIN_VERSION, VERSION};
use sago_datasets::{write_scene, Error, Features, MaskRef, ReadOptions, Scene, SceneFile};

fn open_bytes(bytes: &[u8]) -> Result<SceneFile, Error> {
    SceneFile::from_bytes("mem.sago", bytes, ReadOptions::default())
}

#[test]
fn round_trip_every_section() {
    let dir = temp_dir("round_trip");
    let path = dir.join("a.sago");
    let scene = full_scene();
    write_scene(&path, &scene).unwrap();
    let f = SceneFile::open(&path).unwrap();
    assert_eq!(f.num_views(), 3);
    assert_eq!((f.width(), f.height()), (6, 5));
    assert_eq!(f.num_instances(), 2);
    assert_eq!(f.instance_names(), ["mug", "ball"]);
    assert_eq!(f.camera(1), scene.cameras[1]);
    assert_eq!(f.image(2), scene.image(2));
    match f.mask(1).unwrap() {
        MaskRef::U16(m) => assert_eq!(m[..4], [0, 1, 2, 0]),
        MaskRef::U8(_) => panic!("u16 masks read back as u8"),
    }
    let sup = f.supervision().unwrap();
    assert_eq!(sup.producer, "test-model");
    assert_eq!((sup.k, sup.c, sup.d), (2, 3, 4));
    let (m2, l2) = f.supervision_view(2).unwrap();
    let want = scene.supervision.as_ref().unwrap();
    assert_eq!(m2, &want.masks[2 * 60..3 * 60]);
    assert_eq!(l2, &want.logits[12..18]);
    let feat = f.features().unwrap();
    let want = scene.features.as_ref().unwrap();
    assert_eq!(feat.backbone, "test-backbone layer 3 @ 24px");
    assert_eq!((feat.grid_h, feat.grid_w, feat.channels), (2, 3, 4));
    assert_eq!(feat.data, &want.data[..]);
    assert_eq!(f.features_view(1).unwrap(), &want.data[24..48]);
    assert_eq!(f.version(), 2);
    assert_eq!(std::fs::read(&path).unwrap()[8..12], 2u32.to_le_bytes());
    let sec = f.sections().iter().find(|s| s.name == "features").unwrap();
    assert_eq!(sec.shape, [3, 2, 3, 4]);
    assert_eq!(sec.dtype.name(), "f16");
    assert_eq!(sec.length, 3 * 2 * 3 * 4 * 2);
    assert_eq!(f.to_scene(), scene);
    for s in f.sections() {
        assert_eq!(s.offset % ALIGN, 0, "section {} is not aligned", s.name);
    }
    // Zero-copy: the image slice points into the mapped file at its section's offset.
    let images = f.sections().iter().find(|s| s.name == "images").unwrap();
    let base = f.images().as_ptr() as usize - images.offset as usize;
    assert_eq!(
        f.cameras_raw().as_ptr() as usize - base,
        f.sections()[0].offset as usize
    );
    // No temporary files are left behind.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["a.sago"]);
}

#[test]
fn minimal_scene_and_overwrite() {
    let dir = temp_dir("minimal");
    let path = dir.join("m.sago");
    write_scene(&path, &full_scene()).unwrap();
    write_scene(&path, &minimal_scene()).unwrap();
    let f = SceneFile::open(&path).unwrap();
    assert_eq!(f.to_scene(), minimal_scene());
    assert!(f.mask(0).is_none() && f.depth(0).is_none() && f.points().is_none());
    assert!(f.supervision().is_none());
    assert!(f.features().is_none() && f.features_view(0).is_none());
    assert_eq!(f.version(), 1);
}

#[test]
fn u8_masks() {
    let mut s = full_scene();
    s.masks = Some(sago_datasets::Masks::U8(
        (0..3 * 30).map(|i| (i % 3) as u8).collect(),
    ));
    let bytes = encode_scene(Path::new("u8.sago"), &s).unwrap();
    let f = open_bytes(&bytes).unwrap();
    assert!(matches!(f.mask(0), Some(MaskRef::U8(_))));
    assert_eq!(f.to_scene(), s);
}

/// Which region of the file a byte belongs to, to check that errors name it.
fn region_of(f: &SceneFile, i: u64) -> String {
    if i < HEADER_LEN as u64 {
        return "header".into();
    }
    for s in f.sections() {
        if i >= s.offset && i < s.offset + s.length {
            return s.name.clone();
        }
    }
    let m_off = u64::from_le_bytes(f_bytes_header(f)[16..24].try_into().unwrap());
    if i >= m_off {
        "manifest".into()
    } else {
        "padding".into()
    }
}

fn f_bytes_header(f: &SceneFile) -> Vec<u8> {
    std::fs::read(f.path()).unwrap()[..HEADER_LEN].to_vec()
}

/// Flip every byte of a real written file, one at a time: each corruption must be reported
/// as an error (never a panic, never accepted), and the error must name the damaged region.
#[test]
fn every_corrupted_byte_is_detected() {
    let dir = temp_dir("corrupt");
    let path = dir.join("c.sago");
    write_scene(&path, &full_scene()).unwrap();
    let good = std::fs::read(&path).unwrap();
    let f = SceneFile::open(&path).unwrap();
    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    let mut bytes = good.clone();
    for i in 0..good.len() {
        bytes[i] ^= 0x5a;
        let err = match open_bytes(&bytes) {
            Ok(_) => panic!(
                "flipping byte {i} ({}) went undetected",
                region_of(&f, i as u64)
            ),
            Err(e) => e,
        };
        bytes[i] = good[i];
        let region = region_of(&f, i as u64);
        let msg = err.to_string();
        let named = match region.as_str() {
            "header" => {
                matches!(err, Error::BadMagic { .. } | Error::UnknownVersion { .. })
                    || msg.contains("header")
            }
            "padding" => msg.contains("padding"),
            name => msg.contains(name),
        };
        assert!(named, "byte {i} in {region}: error does not name it: {msg}");
        *counts.entry(region).or_default() += 1;
    }
    for name in [
        "header",
        "manifest",
        "padding",
        "cameras",
        "images",
        "masks",
        "instance_classes",
        "depth",
        "points_xyz",
        "points_rgb",
        "sup_masks",
        "sup_logits",
        "sup_codebook",
        "features",
    ] {
        assert!(
            counts.get(name).copied().unwrap_or(0) > 0,
            "no byte of {name} was corrupted"
        );
    }
}

#[test]
fn every_truncation_is_detected() {
    let bytes = encode_scene(Path::new("t.sago"), &full_scene()).unwrap();
    for len in 0..bytes.len() {
        let err = open_bytes(&bytes[..len])
            .err()
            .unwrap_or_else(|| panic!("prefix of {len} bytes accepted"));
        let msg = err.to_string();
        assert!(
            matches!(err, Error::Truncated { .. } | Error::BadMagic { .. }),
            "prefix of {len} bytes: unexpected error {msg}"
        );
    }
    let mut longer = bytes.clone();
    longer.push(0);
    let msg = open_bytes(&longer).err().unwrap().to_string();
    assert!(msg.contains("file") && msg.contains("length"), "{msg}");
}

/// Corruption on disk goes through the memory-mapped path and names the file.
#[test]
fn corrupted_files_on_disk() {
    let dir = temp_dir("corrupt_disk");
    let path = dir.join("d.sago");
    write_scene(&path, &full_scene()).unwrap();
    let good = std::fs::read(&path).unwrap();
    let sections = SceneFile::open(&path).unwrap().sections().to_vec();
    for s in &sections {
        if s.length == 0 {
            continue;
        }
        let mut bad = good.clone();
        bad[(s.offset + s.length / 2) as usize] ^= 1;
        let p = dir.join(format!("bad_{}.sago", s.name));
        std::fs::write(&p, &bad).unwrap();
        let err = SceneFile::open(&p).err().unwrap();
        assert!(
            matches!(&err, Error::Checksum { section, .. } if section == &s.name),
            "{err}"
        );
        assert!(err.to_string().contains(&format!("bad_{}.sago", s.name)));
        assert_eq!(err.path(), p);
        // Without verification the file opens; check_all still finds the problem.
        let f = SceneFile::open_with(&p, ReadOptions { verify: false }).unwrap();
        assert_eq!(f.check_all().len(), 1);
    }
    let empty = dir.join("empty.sago");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(
        SceneFile::open(&empty),
        Err(Error::Truncated { .. })
    ));
    let text = dir.join("text.sago");
    std::fs::write(&text, b"hello").unwrap();
    assert!(matches!(
        SceneFile::open(&text),
        Err(Error::BadMagic { .. })
    ));
    assert!(matches!(
        SceneFile::open(dir.join("absent.sago")),
        Err(Error::Io { .. })
    ));
}

/// Rewrites the manifest of a container (fixing the header's length and checksums), to craft
/// files whose checksums are right but whose contents are wrong.
fn with_manifest(bytes: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let m_off = u64::from_le_bytes(bytes[16..24].try_into().unwrap()) as usize;
    let mut v: serde_json::Value = serde_json::from_slice(&bytes[m_off..]).unwrap();
    edit(&mut v);
    let json = serde_json::to_vec(&v).unwrap();
    let mut out = bytes[..m_off].to_vec();
    out.extend_from_slice(&json);
    out[24..32].copy_from_slice(&(json.len() as u64).to_le_bytes());
    out[32..36].copy_from_slice(&crc32fast::hash(&json).to_le_bytes());
    let crc = crc32fast::hash(&out[..60]);
    out[60..64].copy_from_slice(&crc.to_le_bytes());
    out
}

/// Rewrites the bytes of one section and its manifest checksum.
fn with_section(bytes: &[u8], name: &str, edit: impl FnOnce(&mut [u8])) -> Vec<u8> {
    let f = open_bytes(bytes).unwrap();
    let s = f
        .sections()
        .iter()
        .find(|s| s.name == name)
        .unwrap()
        .clone();
    let mut out = bytes.to_vec();
    edit(&mut out[s.offset as usize..(s.offset + s.length) as usize]);
    let crc = crc32fast::hash(&out[s.offset as usize..(s.offset + s.length) as usize]);
    with_manifest(&out, |v| {
        for e in v["sections"].as_array_mut().unwrap() {
            if e["name"] == name {
                e["crc32"] = crc.into();
            }
        }
    })
}

fn expect_err(bytes: &[u8], needles: &[&str]) {
    let msg = match open_bytes(bytes) {
        Ok(_) => panic!("accepted; expected an error mentioning {needles:?}"),
        Err(e) => e.to_string(),
    };
    for n in needles {
        assert!(msg.contains(n), "error {msg:?} does not mention {n:?}");
    }
}

#[test]
fn crafted_bad_contents_are_rejected() {
    let good = encode_scene(Path::new("x.sago"), &full_scene()).unwrap();
    assert!(open_bytes(&with_manifest(&good, |_| {})).is_ok());

    let mut v3 = good.clone();
    v3[8] = 3;
    expect_err(&v3, &["header", "unknown version 3", "1..=2"]);
    let mut v0 = good.clone();
    v0[8] = 0;
    expect_err(&v0, &["unknown version 0"]);

    expect_err(
        &with_manifest(&good, |v| v["scene"]["width"] = 0.into()),
        &["width", "1..=16384"],
    );
    expect_err(
        &with_manifest(&good, |v| v["scene"]["views"] = 100000000.into()),
        &["views"],
    );
    expect_err(
        &with_manifest(&good, |v| v["scene"]["height"] = 6.into()),
        &["images", "shape"],
    );
    expect_err(
        &with_manifest(&good, |v| v["bogus"] = 1.into()),
        &["manifest", "bogus"],
    );
    expect_err(
        &with_manifest(&good, |v| v["sections"][1]["offset"] = 4096.into()),
        &["overlap", "cameras", "images"],
    );
    expect_err(
        &with_manifest(&good, |v| v["sections"][1]["offset"] = 4097.into()),
        &["images", "offset"],
    );
    expect_err(
        &with_manifest(&good, |v| v["sections"][1]["offset"] = (1u64 << 40).into()),
        &["images", "truncated"],
    );
    expect_err(
        &with_manifest(&good, |v| v["sections"][1]["dtype"] = "f32".into()),
        &["images", "dtype"],
    );
    expect_err(
        &with_manifest(&good, |v| v["sections"][1]["name"] = "pictures".into()),
        &["section name"],
    );
    expect_err(
        &with_manifest(&good, |v| v["sections"][1]["name"] = "cameras".into()),
        &["cameras", "once"],
    );
    expect_err(
        &with_manifest(&good, |v| {
            v["sections"].as_array_mut().unwrap().remove(1);
        }),
        &["images section"],
    );
    expect_err(
        &with_manifest(&good, |v| {
            v["sections"]
                .as_array_mut()
                .unwrap()
                .retain(|e| e["name"] != "instance_classes");
        }),
        &["masks", "instance_classes"],
    );
    expect_err(
        &with_manifest(&good, |v| v["scene"]["num_classes"] = 3.into()),
        &["instance_classes", "instance 0"],
    );
    expect_err(
        &with_manifest(&good, |v| {
            v["scene"]["instance_names"] = serde_json::json!(["a"])
        }),
        &["instance_names"],
    );
    expect_err(
        &with_manifest(&good, |v| v["scene"]["width"] = serde_json::json!(-1)),
        &["manifest"],
    );

    // Contents with correct checksums.
    let nan_camera = with_section(&good, "cameras", |b| {
        b[0..4].copy_from_slice(&f32::NAN.to_le_bytes())
    });
    expect_err(&nan_camera, &["cameras", "view 0", "fx", "finite"]);
    let skew = with_section(&good, "cameras", |b| {
        // Scale R's first row by 1.1 in view 1.
        for k in 0..3 {
            let at = 80 + 16 + 4 * k;
            let x = f32::from_le_bytes(b[at..at + 4].try_into().unwrap()) * 1.1;
            b[at..at + 4].copy_from_slice(&x.to_le_bytes());
        }
    });
    expect_err(&skew, &["cameras", "view 1", "orthonormal"]);
    let neg_focal = with_section(&good, "cameras", |b| {
        b[4..8].copy_from_slice(&(-1.0f32).to_le_bytes())
    });
    expect_err(&neg_focal, &["fy", "positive"]);
    let mask = with_section(&good, "masks", |b| {
        b[2 * 31..2 * 31 + 2].copy_from_slice(&7u16.to_le_bytes())
    });
    expect_err(&mask, &["masks", "view 1 pixel 1", "0..=2", "found 7"]);
    let depth = with_section(&good, "depth", |b| {
        b[8..12].copy_from_slice(&f32::INFINITY.to_le_bytes())
    });
    expect_err(&depth, &["depth", "element 2"]);
    let logits = with_section(&good, "sup_logits", |b| {
        b[0..4].copy_from_slice(&f32::NAN.to_le_bytes())
    });
    expect_err(&logits, &["sup_logits"]);
}

#[test]
fn writer_rejects_bad_scenes() {
    let dir = temp_dir("writer_rejects");
    let path = dir.join("w.sago");
    let mut s = full_scene();
    s.cameras[2].world_to_camera[0][0] = f32::NAN;
    let msg = write_scene(&path, &s).unwrap_err().to_string();
    assert!(msg.contains("cameras") && msg.contains("view 2"), "{msg}");
    let mut s = full_scene();
    s.images.pop();
    let msg = write_scene(&path, &s).unwrap_err().to_string();
    assert!(msg.contains("images") && msg.contains("length"), "{msg}");
    let mut s = full_scene();
    s.instance_classes.pop();
    s.instance_names.pop();
    let msg = write_scene(&path, &s).unwrap_err().to_string();
    assert!(msg.contains("masks"), "{msg}");
    assert!(!path.exists());
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "a temporary file was left behind"
    );
}

#[test]
fn attach_supervision_in_place() {
    let dir = temp_dir("update");
    let path = dir.join("u.sago");
    let mut s = full_scene();
    let sup = s.supervision.take().unwrap();
    write_scene(&path, &s).unwrap();
    assert!(SceneFile::open(&path).unwrap().supervision().is_none());
    sago_datasets::update_scene(&path, |scene| scene.supervision = Some(sup.clone())).unwrap();
    let f = SceneFile::open(&path).unwrap();
    let got = f.supervision().unwrap();
    assert_eq!((got.k, got.c, got.d, got.producer), (2, 3, 4, "test-model"));
    assert_eq!(got.logits, &sup.logits[..]);
    // A bad edit leaves the original intact.
    let err = sago_datasets::update_scene(&path, |scene| {
        scene.supervision.as_mut().unwrap().logits[0] = f32::NAN
    });
    assert!(err.unwrap_err().to_string().contains("sup_logits"));
    assert!(SceneFile::open(&path).unwrap().supervision().is_some());
}

#[test]
fn inspect_reports_every_problem() {
    let dir = temp_dir("inspect");
    let path = dir.join("i.sago");
    write_scene(&path, &full_scene()).unwrap();
    let good = sago_datasets::container::inspect(&path, None);
    assert!(good.ok() && good.bad_sections().is_empty());
    let text = good.to_text();
    assert!(
        text.contains("views       3 at 6x5") && text.contains("all checks passed"),
        "{text}"
    );
    assert!(
        text.contains("instances   2 (instance:class) 1:4(mug) 2:1(ball)"),
        "{text}"
    );
    assert!(
        text.contains("features    2x3x4 f16 from \"test-backbone layer 3 @ 24px\""),
        "{text}"
    );
    let json = good.to_json();
    assert_eq!(json["sections"].as_array().unwrap().len(), 11);
    assert_eq!(json["version"], 2);
    assert_eq!(
        json["features"],
        serde_json::json!({"backbone": "test-backbone layer 3 @ 24px", "grid": [2, 3], "channels": 4})
    );

    // Two damaged sections: both are reported, not just the first.
    let mut bytes = std::fs::read(&path).unwrap();
    let f = SceneFile::open(&path).unwrap();
    for name in ["images", "depth"] {
        let s = f.sections().iter().find(|s| s.name == name).unwrap();
        bytes[s.offset as usize] ^= 0x10;
    }
    drop(f);
    std::fs::write(&path, &bytes).unwrap();
    let bad = sago_datasets::container::inspect(&path, None);
    assert!(!bad.ok());
    assert_eq!(bad.bad_sections(), ["images", "depth"]);
    let text = bad.to_text();
    assert_eq!(text.matches(" BAD").count(), 2, "{text}");
    assert!(text.contains("PROBLEMS FOUND"));
    assert_eq!(bad.to_json()["ok"], false);

    // A structural problem is reported alone.
    std::fs::write(&path, &bytes[..100]).unwrap();
    let cut = sago_datasets::container::inspect(&path, None);
    assert!(cut.file.is_none() && cut.errors.len() == 1);
    assert!(cut.to_text().contains("truncated"));
}

/// CRC-32 and length of `encode_scene("g.sago", …)` of the fixtures without features, as
/// written before version 2 existed: adding features to the format must not change a byte of
/// files that have none. (Update only together with a deliberate change of the fixtures.)
const GOLDEN_FULL: (usize, u32) = (47220, 0xc53e845a);
const GOLDEN_MINIMAL: (usize, u32) = (12830, 0xa7c84bc8);

#[test]
fn scenes_without_features_stay_version_1() {
    assert_eq!((MIN_VERSION, VERSION), (1, 2));
    let mut full = full_scene();
    full.features = None;
    for (scene, golden) in [(full, GOLDEN_FULL), (minimal_scene(), GOLDEN_MINIMAL)] {
        let bytes = encode_scene(Path::new("g.sago"), &scene).unwrap();
        assert_eq!(bytes[8..12], 1u32.to_le_bytes());
        assert_eq!((bytes.len(), crc32fast::hash(&bytes)), golden);
        let m_off = u64::from_le_bytes(bytes[16..24].try_into().unwrap()) as usize;
        assert!(!String::from_utf8_lossy(&bytes[m_off..]).contains("features"));
        let f = open_bytes(&bytes).unwrap();
        assert_eq!(f.version(), 1);
        assert_eq!(f.to_scene(), scene);
    }
    let with = encode_scene(Path::new("g.sago"), &full_scene()).unwrap();
    assert_eq!(with[8..12], 2u32.to_le_bytes());
}

/// A v2 file without features (no writer of this crate makes one) is still a valid file.
#[test]
fn version_2_without_features_is_accepted() {
    let mut s = full_scene();
    s.features = None;
    let mut bytes = encode_scene(Path::new("v.sago"), &s).unwrap();
    bytes[8] = 2;
    let bytes = with_manifest(&bytes, |_| {});
    let f = open_bytes(&bytes).unwrap();
    assert_eq!(f.version(), 2);
    assert_eq!(f.to_scene(), s);
}

#[test]
fn crafted_bad_features_are_rejected() {
    let good = encode_scene(Path::new("x.sago"), &full_scene()).unwrap();
    let f16 = |view: usize, i: usize, bits: u16| {
        with_section(&good, "features", move |b| {
            let at = 2 * (view * 24 + i);
            b[at..at + 2].copy_from_slice(&bits.to_le_bytes())
        })
    };
    expect_err(
        &f16(1, 5, 0x7e00),
        &["mem.sago", "features", "view 1 element 5", "finite", "NaN"],
    );
    expect_err(
        &f16(2, 23, 0xfc00),
        &["features", "view 2 element 23", "-inf"],
    );
    expect_err(&f16(0, 0, 0x7c00), &["features", "view 0 element 0", "inf"]);
    // Largest finite, smallest subnormal and negative zero are fine.
    for bits in [0x7bff, 0xfbff, 0x0001, 0x8000] {
        assert!(open_bytes(&f16(0, 3, bits)).is_ok(), "{bits:#x}");
    }
    // Without verification the file opens and check_all finds the value.
    let nan = f16(1, 5, 0x7e00);
    let f = SceneFile::from_bytes("x.sago", &nan, ReadOptions { verify: false }).unwrap();
    assert_eq!(f.features_view(1).unwrap()[5], 0x7e00);
    assert!(f.check_all()[0].to_string().contains("view 1 element 5"));

    // Version 1 cannot hold features.
    let mut v1 = good.clone();
    v1[8] = 1;
    expect_err(
        &with_manifest(&v1, |_| {}),
        &[
            "mem.sago",
            "manifest",
            "features",
            "version 1",
            "need version 2",
        ],
    );
    // Metadata and section come together.
    expect_err(
        &with_manifest(&good, |v| {
            v["sections"]
                .as_array_mut()
                .unwrap()
                .retain(|e| e["name"] != "features");
        }),
        &["manifest", "features", "metadata without section"],
    );
    expect_err(
        &with_manifest(&good, |v| {
            v.as_object_mut().unwrap().remove("features");
        }),
        &["manifest", "features", "section without metadata"],
    );
    // Limits.
    let cases: [(&str, serde_json::Value, &[&str]); 7] = [
        (
            "grid",
            serde_json::json!([0, 3]),
            &["manifest.features", "grid[0]", "1..=1024", "found 0"],
        ),
        ("grid", serde_json::json!([2, 0]), &["grid[1]", "found 0"]),
        (
            "grid",
            serde_json::json!([2, 1025]),
            &["grid[1]", "1..=1024"],
        ),
        ("channels", serde_json::json!(0), &["channels", "1..=4096"]),
        (
            "channels",
            serde_json::json!(4097),
            &["channels", "1..=4096"],
        ),
        (
            "backbone",
            serde_json::json!(""),
            &["backbone", "non-empty", "256 bytes"],
        ),
        (
            "backbone",
            serde_json::json!("b".repeat(257)),
            &["backbone", "257 bytes"],
        ),
    ];
    for (field, value, needles) in cases {
        expect_err(
            &with_manifest(&good, |v| v["features"][field] = value),
            needles,
        );
    }
    expect_err(
        &with_manifest(&good, |v| {
            v["features"]["grid"] = serde_json::json!([2, 3, 1])
        }),
        &["manifest"],
    );
    expect_err(
        &with_manifest(&good, |v| v["features"]["layer"] = 3.into()),
        &["manifest", "layer"],
    );
    // Shape, dtype and length of the section follow the metadata.
    expect_err(
        &with_manifest(&good, |v| v["features"]["channels"] = 5.into()),
        &["section features", "shape", "[3, 2, 3, 5]"],
    );
    let last = |v: &mut serde_json::Value| -> usize {
        let secs = v["sections"].as_array().unwrap();
        secs.iter().position(|e| e["name"] == "features").unwrap()
    };
    expect_err(
        &with_manifest(&good, |v| {
            let i = last(v);
            v["sections"][i]["dtype"] = "u16".into();
        }),
        &["section features", "dtype", "f16"],
    );
    expect_err(
        &with_manifest(&good, |v| {
            let i = last(v);
            v["sections"][i]["length"] = 142.into();
        }),
        &["section features", "length", "144 bytes"],
    );
}

#[test]
fn writer_rejects_bad_features() {
    let dir = temp_dir("writer_features");
    let path = dir.join("wf.sago");
    let check = |edit: &dyn Fn(&mut Features), needles: &[&str]| {
        let mut s = full_scene();
        edit(s.features.as_mut().unwrap());
        let msg = write_scene(&path, &s).unwrap_err().to_string();
        for n in needles {
            assert!(msg.contains(n), "error {msg:?} does not mention {n:?}");
        }
    };
    check(
        &|f| f.data[30] = 0x7e01,
        &["wf.sago", "features", "view 1 element 6", "NaN"],
    );
    check(
        &|f| f.data[0] = 0xfc00,
        &["features", "view 0 element 0", "-inf"],
    );
    check(
        &|f| f.data.push(0),
        &["features", "length", "72 elements", "found 73"],
    );
    check(&|f| f.channels = 3, &["features", "length", "54 elements"]);
    check(&|f| f.grid_h = 0, &["features", "grid[0]", "found 0"]);
    check(&|f| f.grid_w = 2000, &["features", "grid[1]", "1..=1024"]);
    check(
        &|f| f.channels = 5000,
        &["features", "channels", "1..=4096"],
    );
    check(
        &|f| f.backbone.clear(),
        &["features", "backbone", "non-empty"],
    );
    check(
        &|f| f.backbone = "x".repeat(300),
        &["backbone", "300 bytes"],
    );
    assert!(!path.exists());
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "a temporary file was left behind"
    );
}

#[test]
fn attach_features_in_place() {
    let dir = temp_dir("update_features");
    let path = dir.join("uf.sago");
    let mut s = full_scene();
    let feat = s.features.take().unwrap();
    write_scene(&path, &s).unwrap();
    assert_eq!(SceneFile::open(&path).unwrap().version(), 1);
    sago_datasets::update_scene(&path, |scene| scene.features = Some(feat.clone())).unwrap();
    let f = SceneFile::open(&path).unwrap();
    assert_eq!(f.version(), 2);
    assert_eq!(f.features().unwrap().data, &feat.data[..]);
    drop(f);
    // Other edits keep the features.
    sago_datasets::update_scene(&path, |scene| scene.name = "renamed".into()).unwrap();
    let f = SceneFile::open(&path).unwrap();
    assert_eq!((f.name(), f.version()), ("renamed", 2));
    let back: Scene = f.to_scene();
    assert_eq!(back.features.as_ref(), Some(&feat));
    drop(f);
    // A bad edit leaves the original intact.
    let err = sago_datasets::update_scene(&path, |scene| {
        scene.features.as_mut().unwrap().data[0] = 0x7c00
    });
    assert!(err.unwrap_err().to_string().contains("features"));
    assert!(SceneFile::open(&path).unwrap().features().is_some());
    // Dropping the features goes back to version 1.
    sago_datasets::update_scene(&path, |scene| scene.features = None).unwrap();
    let f = SceneFile::open(&path).unwrap();
    assert!(f.version() == 1 && f.features().is_none());
}
