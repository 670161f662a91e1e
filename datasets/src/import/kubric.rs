//! One scene folder of Kubric's standard output (MOVi-style): `rgba_00000.png`…,
//! `segmentation_00000.png`… (0 = background, instance index + 1) and `metadata.json` with the
//! Blender camera (positions, quaternions (w, x, y, z) of camera-to-world, looking along −z
//! with +y up; focal length and sensor width in mm). `asset_id`s become instance names, so
//! that [`super::add_to_dataset`] gives the same object the same class across scenes.
//! Depth (`depth_*.tiff`, Kubric's distance from the camera centre along each pixel's ray) is
//! imported when every frame has one, converted to z-depth along the camera axis.

use std::path::Path;

use serde::Deserialize;

use super::nerf::load_frame;
use super::{check_rotation, par_map, scene_name_of, ImportOptions, ImportReport};
use crate::container::{Camera, Masks, Scene};
use crate::error::{Error, Result};
use crate::geom;
use crate::image_io::{
    fit_size, read_depth_tiff, read_label_png, remap_labels, remap_nearest_f32, Intrinsics,
};

#[derive(Debug, Deserialize)]
struct Meta {
    width: u32,
    height: u32,
    num_frames: usize,
    num_instances: usize,
}

#[derive(Debug, Deserialize)]
struct Cam {
    focal_length: f64,
    sensor_width: f64,
    positions: Vec<[f64; 3]>,
    quaternions: Vec<[f64; 4]>,
}

#[derive(Debug, Deserialize)]
struct Instance {
    asset_id: String,
}

#[derive(Debug, Deserialize)]
struct MetadataJson {
    metadata: Meta,
    camera: Cam,
    #[serde(default)]
    instances: Vec<Instance>,
}

/// Imports one Kubric scene folder.
pub fn import(src: &Path, opts: &ImportOptions) -> Result<(Scene, ImportReport)> {
    let mpath = src.join("metadata.json");
    let bytes = std::fs::read(&mpath).map_err(|e| Error::io(&mpath, "read", e))?;
    let m: MetadataJson =
        serde_json::from_slice(&bytes).map_err(|e| Error::parse(&mpath, "metadata.json", e))?;
    let (w, h, f) = (m.metadata.width, m.metadata.height, m.metadata.num_frames);
    let bad = |field: &str, expected: String, found: String| {
        Err(Error::invalid(
            &mpath,
            "metadata.json",
            field,
            expected,
            found,
        ))
    };
    let max = crate::container::MAX_SIDE;
    if w == 0 || h == 0 || w > max || h > max {
        return bad(
            "metadata.width/height",
            format!("sides in 1..={max}"),
            format!("{w}x{h}"),
        );
    }
    if f == 0 {
        return bad("metadata.num_frames", "at least 1".into(), "0".into());
    }
    if m.camera.positions.len() != f || m.camera.quaternions.len() != f {
        return bad(
            "camera.positions / camera.quaternions",
            format!("{f} entries each (num_frames)"),
            format!(
                "{} and {}",
                m.camera.positions.len(),
                m.camera.quaternions.len()
            ),
        );
    }
    if m.instances.len() != m.metadata.num_instances {
        return bad(
            "instances",
            format!("{} entries (num_instances)", m.metadata.num_instances),
            m.instances.len().to_string(),
        );
    }
    let (fl, sw) = (m.camera.focal_length, m.camera.sensor_width);
    if !(fl.is_finite() && fl > 0.0 && sw.is_finite() && sw > 0.0) {
        return bad(
            "camera.focal_length / sensor_width",
            "positive numbers".into(),
            format!("{fl} / {sw}"),
        );
    }
    let fx = fl / sw * w as f64;
    let k = Intrinsics {
        fx,
        fy: fx,
        cx: 0.5 * w as f64,
        cy: 0.5 * h as f64,
    };
    let mut w2c = Vec::with_capacity(f);
    for i in 0..f {
        let q = m.camera.quaternions[i];
        let p = m.camera.positions[i];
        let what = format!("camera frame {i}");
        let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 || p.iter().any(|x| !x.is_finite()) {
            return Err(Error::invalid(
                &mpath,
                &what,
                "quaternion / position",
                "a finite unit quaternion (w, x, y, z) and position",
                format!("{q:?} {p:?}"),
            ));
        }
        let r = geom::quat_to_mat(q);
        check_rotation(&mpath, &what, &r)?;
        w2c.push(geom::w2c_from_c2w_cv(&geom::gl_to_cv_c2w(&r), p));
    }
    let names: Vec<(String, String)> = (0..f)
        .map(|i| {
            (
                format!("rgba_{i:05}.png"),
                format!("segmentation_{i:05}.png"),
            )
        })
        .collect();
    let missing: Vec<String> = names
        .iter()
        .filter(|(r, _)| !src.join(r).is_file())
        .map(|(r, _)| r.clone())
        .collect();
    if !missing.is_empty() && (!opts.skip_missing || missing.len() == f) {
        return Err(Error::MissingFrames {
            path: src.to_path_buf(),
            total: f,
            missing,
        });
    }
    let keep: Vec<usize> = (0..f)
        .filter(|&i| src.join(&names[i].0).is_file())
        .collect();
    let has_seg = keep.iter().all(|&i| src.join(&names[i].1).is_file());
    let depth_name = |i: usize| format!("depth_{i:05}.tiff");
    let has_depth = keep.iter().all(|&i| src.join(depth_name(i)).is_file());
    let (ow, oh) = fit_size(w, h, opts.max_size);
    let n_inst = m.metadata.num_instances;
    let frames = par_map(&keep, opts.threads, |&i| -> Result<_> {
        let rgba = src.join(&names[i].0);
        let fr = load_frame(
            &rgba,
            (Some(w as f64), Some(h as f64)),
            |_, _| Ok(k),
            [0.0; 4],
            opts.max_size,
        )?;
        let seg = if has_seg {
            let sp = src.join(&names[i].1);
            let (sw, sh, labels) = read_label_png(&sp)?;
            if (sw, sh) != (w, h) {
                return Err(Error::invalid(
                    &sp,
                    "image",
                    "size",
                    format!("{w}x{h} (metadata)"),
                    format!("{sw}x{sh}"),
                ));
            }
            if let Some(&bad) = labels.iter().find(|&&l| l as usize > n_inst) {
                return Err(Error::invalid(
                    &sp,
                    "segmentation",
                    "value",
                    format!("0..={n_inst} (num_instances)"),
                    bad,
                ));
            }
            let (fx, fy) = (w as f64 / ow as f64, h as f64 / oh as f64);
            Some(remap_labels(&labels, w, h, ow, oh, |x, y| (x * fx, y * fy)))
        } else {
            None
        };
        let depth = if has_depth {
            let dp = src.join(depth_name(i));
            let (dw, dh, range) = read_depth_tiff(&dp)?;
            if (dw, dh) != (w, h) {
                return Err(Error::invalid(
                    &dp,
                    "image",
                    "size",
                    format!("{w}x{h} (metadata)"),
                    format!("{dw}x{dh}"),
                ));
            }
            // Distance along the ray → z-depth: divide by the length of (x/z, y/z, 1).
            let mut z = range;
            for (p, d) in z.iter_mut().enumerate() {
                let (u, v) = ((p % w as usize) as f64 + 0.5, (p / w as usize) as f64 + 0.5);
                let (x, y) = ((u - k.cx) / k.fx, (v - k.cy) / k.fy);
                let zd = *d as f64 / (x * x + y * y + 1.0).sqrt();
                *d = if zd.is_finite() && zd > 0.0 {
                    zd as f32
                } else {
                    0.0
                };
            }
            Some(remap_nearest_f32(&z, w, h, ow, oh))
        } else {
            None
        };
        Ok((fr, seg, depth))
    });
    let mut scene = Scene::new(scene_name_of(src), ow, oh);
    let mut masks = Vec::new();
    let mut depth = Vec::new();
    for (r, &i) in frames.into_iter().zip(&keep) {
        let (fr, seg, dep) = r?;
        if let Some(d) = dep {
            depth.extend(d);
        }
        scene.cameras.push(Camera {
            fx: fr.k.fx as f32,
            fy: fr.k.fy as f32,
            cx: fr.k.cx as f32,
            cy: fr.k.cy as f32,
            world_to_camera: w2c[i],
        });
        scene.images.extend_from_slice(&fr.rgb);
        if let Some(s) = seg {
            masks.extend(s);
        }
    }
    if has_depth {
        scene.depth = Some(depth);
    }
    if has_seg {
        scene.masks = Some(if n_inst <= 255 {
            Masks::U8(masks.iter().map(|&v| v as u8).collect())
        } else {
            Masks::U16(masks)
        });
        scene.instance_names = m.instances.iter().map(|i| i.asset_id.clone()).collect();
        super::assign_classes_locally(&mut scene);
    }
    let report = ImportReport {
        frames_listed: f,
        frames_imported: keep.len(),
        skipped_missing: missing,
        source_size: (w, h),
        output_size: (ow, oh),
    };
    Ok((scene, report))
}
