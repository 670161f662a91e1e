//! OCTScenes-A: images `[scene]_[frame].png` with segmentations of the same name in another
//! folder (0 = background, instance index + 1). The dataset publishes no camera poses, so
//! poses come from a supplied `transforms.json` or COLMAP model whose image names match the
//! image files by stem. Instance classes are unknown ([`crate::container::UNKNOWN_CLASS`]).

use std::path::{Path, PathBuf};

use super::nerf::load_frame;
use super::{colmap, nerf, par_map, ImportOptions, ImportReport};
use crate::container::{Camera, Masks, Scene, UNKNOWN_CLASS};
use crate::error::{Error, Result};
use crate::image_io::{fit_size, read_label_png, remap_labels, Intrinsics};

/// One pose from the supplied file, keyed by image stem.
struct Pose {
    stem: String,
    k: Intrinsics,
    dist: [f64; 4],
    size: Option<(u32, u32)>,
    w2c: [[f32; 4]; 4],
}

fn stem(s: &str) -> String {
    Path::new(s)
        .file_stem()
        .map(|x| x.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn load_poses(poses: &Path, image_size: (u32, u32)) -> Result<Vec<Pose>> {
    let is_json =
        poses.extension().is_some_and(|e| e == "json") || poses.join("transforms.json").is_file();
    if is_json {
        let (path, frames) = nerf::load_transforms(poses)?;
        frames
            .iter()
            .map(|f| {
                let (w, h) = match f.size {
                    (Some(w), Some(h)) => (w.round() as u32, h.round() as u32),
                    _ => image_size,
                };
                Ok(Pose {
                    stem: stem(&f.file_path),
                    k: f.intrinsics(&path, w, h)?,
                    dist: f.dist,
                    size: Some((w, h)),
                    w2c: f.world_to_camera(),
                })
            })
            .collect()
    } else {
        let dir = colmap::find_model_dir(poses).ok_or_else(|| Error::Missing {
            path: poses.to_path_buf(),
            what: "poses: a transforms.json or a COLMAP model".into(),
        })?;
        let model = colmap::read_model(&dir)?;
        let images_file = dir.join("images");
        model
            .images
            .iter()
            .map(|im| {
                let c = model.cameras.get(&im.camera_id).ok_or_else(|| {
                    Error::invalid(
                        &images_file,
                        format!("image {}", im.name),
                        "camera_id",
                        "a known camera",
                        im.camera_id,
                    )
                })?;
                Ok(Pose {
                    stem: stem(&im.name),
                    k: c.k,
                    dist: c.dist,
                    size: Some((c.width, c.height)),
                    w2c: im.world_to_camera(&images_file)?,
                })
            })
            .collect()
    }
}

/// The frames of `scene` in `images`: files `{scene}_{frame}.png`, sorted by frame number.
fn list_frames(images: &Path, scene: &str) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    let prefix = format!("{scene}_");
    for e in std::fs::read_dir(images).map_err(|e| Error::io(images, "list", e))? {
        let p = e.map_err(|e| Error::io(images, "list", e))?.path();
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if let Some(rest) = name
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".png"))
        {
            if let Ok(frame) = rest.parse::<u64>() {
                out.push((frame, p));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Imports scene `scene` of an OCTScenes-A folder. `segmentations` defaults to
/// `images/segmentations`, then `images/../segmentations`; without one, no masks are imported.
pub fn import(
    images: &Path,
    scene: &str,
    poses: &Path,
    segmentations: Option<&Path>,
    opts: &ImportOptions,
) -> Result<(Scene, ImportReport)> {
    let frames = list_frames(images, scene)?;
    if frames.is_empty() {
        return Err(Error::Missing {
            path: images.to_path_buf(),
            what: format!("images named {scene}_<frame>.png"),
        });
    }
    let first = crate::image_io::read_image(&frames[0].1)?;
    let size = (first.width, first.height);
    let poses_list = load_poses(poses, size)?;
    let seg_dir = segmentations.map(Path::to_path_buf).or_else(|| {
        [
            images.join("segmentations"),
            images.join("../segmentations"),
        ]
        .into_iter()
        .find(|d| d.is_dir())
    });
    let mut matched = Vec::new();
    let mut missing = Vec::new();
    for (_, p) in &frames {
        let st = stem(&p.to_string_lossy());
        match poses_list.iter().find(|q| q.stem == st) {
            Some(q) => matched.push((p.clone(), q)),
            None => missing.push(format!("{st} (no pose in {})", poses.display())),
        }
    }
    if !missing.is_empty() && (!opts.skip_missing || matched.is_empty()) {
        return Err(Error::MissingFrames {
            path: images.to_path_buf(),
            total: frames.len(),
            missing,
        });
    }
    let (ow, oh) = fit_size(size.0, size.1, opts.max_size);
    let loaded = par_map(&matched, opts.threads, |(p, q)| -> Result<_> {
        let expected = q
            .size
            .map(|(w, h)| (Some(w as f64), Some(h as f64)))
            .unwrap_or((None, None));
        let fr = load_frame(p, expected, |_, _| Ok(q.k), q.dist, opts.max_size)?;
        let seg = match &seg_dir {
            Some(d) => {
                let sp = d.join(p.file_name().unwrap_or_default());
                let (sw, sh, labels) = read_label_png(&sp)?;
                if (sw, sh) != (fr.source_size.0, fr.source_size.1) {
                    return Err(Error::invalid(
                        &sp,
                        "image",
                        "size",
                        format!("{}x{} (the image's)", fr.source_size.0, fr.source_size.1),
                        format!("{sw}x{sh}"),
                    ));
                }
                let (fx, fy) = (sw as f64 / ow as f64, sh as f64 / oh as f64);
                Some(remap_labels(&labels, sw, sh, ow, oh, |x, y| {
                    (x * fx, y * fy)
                }))
            }
            None => None,
        };
        Ok((fr, seg))
    });
    let mut out = Scene::new(scene, ow, oh);
    let mut masks = Vec::new();
    for (r, (_, q)) in loaded.into_iter().zip(&matched) {
        let (fr, seg) = r?;
        if fr.size != (ow, oh) {
            return Err(Error::invalid(
                images,
                "image",
                "size",
                format!("{}x{} (as the first frame)", size.0, size.1),
                format!("{}x{}", fr.source_size.0, fr.source_size.1),
            ));
        }
        out.cameras.push(Camera {
            fx: fr.k.fx as f32,
            fy: fr.k.fy as f32,
            cx: fr.k.cx as f32,
            cy: fr.k.cy as f32,
            world_to_camera: q.w2c,
        });
        out.images.extend_from_slice(&fr.rgb);
        if let Some(s) = seg {
            masks.extend(s);
        }
    }
    if seg_dir.is_some() {
        let n = masks.iter().copied().max().unwrap_or(0) as usize;
        out.instance_classes = vec![UNKNOWN_CLASS; n];
        out.masks = Some(if n <= 255 {
            Masks::U8(masks.iter().map(|&v| v as u8).collect())
        } else {
            Masks::U16(masks)
        });
    }
    let report = ImportReport {
        frames_listed: frames.len(),
        frames_imported: matched.len(),
        skipped_missing: missing,
        source_size: size,
        output_size: (ow, oh),
    };
    Ok((out, report))
}
