//! NeRF-synthetic / instant-ngp `transforms.json`: OpenGL camera-to-world matrices,
//! `camera_angle_x` or `fl_x`/`fl_y`/`cx`/`cy`, optional OpenCV radial-tangential distortion
//! (k1, k2, p1, p2, undistorted on import), masks from alpha when every image has one.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{check_rotation, par_map, scene_name_of, ImportOptions, ImportReport};
use crate::container::{Camera, Masks, Scene, UNKNOWN_CLASS};
use crate::error::{Error, Result};
use crate::geom::{self, M3};
use crate::image_io::{self, fit_size, undistort_resize, Image8, Intrinsics};

/// Camera fields that may appear at the top level and, overriding it, in a frame.
#[derive(Clone, Debug, Default, Deserialize)]
struct CamFields {
    camera_angle_x: Option<f64>,
    camera_angle_y: Option<f64>,
    fl_x: Option<f64>,
    fl_y: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    w: Option<f64>,
    h: Option<f64>,
    k1: Option<f64>,
    k2: Option<f64>,
    p1: Option<f64>,
    p2: Option<f64>,
}

impl CamFields {
    fn or(&self, base: &CamFields) -> CamFields {
        CamFields {
            camera_angle_x: self.camera_angle_x.or(base.camera_angle_x),
            camera_angle_y: self.camera_angle_y.or(base.camera_angle_y),
            fl_x: self.fl_x.or(base.fl_x),
            fl_y: self.fl_y.or(base.fl_y),
            cx: self.cx.or(base.cx),
            cy: self.cy.or(base.cy),
            w: self.w.or(base.w),
            h: self.h.or(base.h),
            k1: self.k1.or(base.k1),
            k2: self.k2.or(base.k2),
            p1: self.p1.or(base.p1),
            p2: self.p2.or(base.p2),
        }
    }
}

#[derive(Debug, Deserialize)]
struct FrameJson {
    file_path: String,
    transform_matrix: [[f64; 4]; 4],
    #[serde(flatten)]
    cam: CamFields,
}

#[derive(Debug, Deserialize)]
struct TransformsJson {
    #[serde(flatten)]
    cam: CamFields,
    frames: Vec<FrameJson>,
}

/// One frame of a transforms.json, resolved.
#[derive(Clone, Debug)]
pub struct PoseFrame {
    /// `file_path` as written in the file.
    pub file_path: String,
    /// The image file, if it exists (with `.png` / `.jpg` tried when the path has no extension).
    pub image: Option<PathBuf>,
    /// Camera-to-world rotation (OpenGL axes) and centre as given.
    pub c2w_gl: M3,
    pub center: [f64; 3],
    /// Intrinsics and image size if given by the file (else taken from the image).
    pub fl: (Option<f64>, Option<f64>),
    pub angle: (Option<f64>, Option<f64>),
    pub c: (Option<f64>, Option<f64>),
    pub size: (Option<f64>, Option<f64>),
    pub dist: [f64; 4],
}

fn resolve_image(base: &Path, file_path: &str) -> Option<PathBuf> {
    let p = base.join(file_path);
    if p.is_file() {
        return Some(p);
    }
    if p.extension().is_none() {
        for ext in ["png", "jpg", "jpeg", "PNG", "JPG"] {
            let q = p.with_extension(ext);
            if q.is_file() {
                return Some(q);
            }
        }
    }
    None
}

/// Parses `transforms.json` at `path` (or, for a folder, its `transforms.json` or else
/// `transforms_train.json`) and checks every pose.
pub fn load_transforms(path: &Path) -> Result<(PathBuf, Vec<PoseFrame>)> {
    let path = if path.is_dir() {
        // instant-ngp writes transforms.json; NeRF-synthetic has one file per split.
        ["transforms.json", "transforms_train.json"]
            .iter()
            .map(|n| path.join(n))
            .find(|p| p.is_file())
            .ok_or_else(|| Error::Missing {
                path: path.to_path_buf(),
                what: "transforms.json or transforms_train.json (or pass the file itself)".into(),
            })?
    } else {
        path.to_path_buf()
    };
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, "read", e))?;
    let frames = parse_transforms(&path, &bytes)?;
    Ok((path, frames))
}

/// Parses the bytes of a transforms.json located at `path` (image paths are resolved relative
/// to its folder) and checks every pose.
pub fn parse_transforms(path: &Path, bytes: &[u8]) -> Result<Vec<PoseFrame>> {
    let path = path.to_path_buf();
    let t: TransformsJson =
        serde_json::from_slice(bytes).map_err(|e| Error::parse(&path, "transforms.json", e))?;
    if t.frames.is_empty() {
        return Err(Error::invalid(
            &path,
            "transforms.json",
            "frames",
            "at least one frame",
            0,
        ));
    }
    let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut out = Vec::with_capacity(t.frames.len());
    for (i, f) in t.frames.iter().enumerate() {
        let what = format!("frames[{i}] ({})", f.file_path);
        let m = &f.transform_matrix;
        if m.iter().flatten().any(|x| !x.is_finite()) {
            return Err(Error::invalid(
                &path,
                &what,
                "transform_matrix",
                "finite entries",
                format!("{m:?}"),
            ));
        }
        if m[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(Error::invalid(
                &path,
                &what,
                "transform_matrix last row",
                "[0, 0, 0, 1]",
                format!("{:?}", m[3]),
            ));
        }
        let r = [
            [m[0][0], m[0][1], m[0][2]],
            [m[1][0], m[1][1], m[1][2]],
            [m[2][0], m[2][1], m[2][2]],
        ];
        check_rotation(&path, &what, &r)?;
        let c = f.cam.or(&t.cam);
        for (name, v) in [
            ("fl_x", c.fl_x),
            ("fl_y", c.fl_y),
            ("camera_angle_x", c.camera_angle_x),
            ("w", c.w),
            ("h", c.h),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    return Err(Error::invalid(&path, &what, name, "a positive number", v));
                }
            }
        }
        let dist = [
            c.k1.unwrap_or(0.0),
            c.k2.unwrap_or(0.0),
            c.p1.unwrap_or(0.0),
            c.p2.unwrap_or(0.0),
        ];
        if dist.iter().any(|x| !x.is_finite()) {
            return Err(Error::invalid(
                &path,
                &what,
                "k1/k2/p1/p2",
                "finite numbers",
                format!("{dist:?}"),
            ));
        }
        out.push(PoseFrame {
            file_path: f.file_path.clone(),
            image: resolve_image(&base, &f.file_path),
            c2w_gl: r,
            center: [m[0][3], m[1][3], m[2][3]],
            fl: (c.fl_x, c.fl_y),
            angle: (c.camera_angle_x, c.camera_angle_y),
            c: (c.cx, c.cy),
            size: (c.w, c.h),
            dist,
        });
    }
    Ok(out)
}

impl PoseFrame {
    /// Intrinsics for an image of `w`×`h` pixels.
    pub fn intrinsics(&self, path: &Path, w: u32, h: u32) -> Result<Intrinsics> {
        let (w, h) = (w as f64, h as f64);
        let fx = match (self.fl.0, self.angle.0) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * w / (0.5 * a).tan(),
            (None, None) => {
                return Err(Error::invalid(
                    path,
                    &self.file_path,
                    "fl_x / camera_angle_x",
                    "one of them",
                    "neither",
                ))
            }
        };
        let fy = match (self.fl.1, self.angle.1) {
            (Some(f), _) => f,
            // With only camera_angle_x, pixels are square (the NeRF-synthetic convention).
            _ => fx,
        };
        Ok(Intrinsics {
            fx,
            fy,
            cx: self.c.0.unwrap_or(0.5 * w),
            cy: self.c.1.unwrap_or(0.5 * h),
        })
    }

    /// World-to-camera in OpenCV axes.
    pub fn world_to_camera(&self) -> [[f32; 4]; 4] {
        geom::w2c_from_c2w_cv(&geom::gl_to_cv_c2w(&self.c2w_gl), self.center)
    }
}

/// One decoded, undistorted, resized frame.
pub(crate) struct Frame {
    pub rgb: Vec<u8>,
    pub alpha: Option<Vec<u8>>,
    pub k: Intrinsics,
    pub size: (u32, u32),
    pub source_size: (u32, u32),
}

/// Decodes an image, checks its size against `expected` (when given), composites alpha over
/// black, undistorts with `dist` and resizes for `max_size`.
pub(crate) fn load_frame(
    image: &Path,
    expected: (Option<f64>, Option<f64>),
    intr: impl Fn(u32, u32) -> Result<Intrinsics>,
    dist: [f64; 4],
    max_size: Option<u32>,
) -> Result<Frame> {
    let img = image_io::read_image(image)?;
    if let (Some(ew), Some(eh)) = expected {
        if (ew.round() as u32, eh.round() as u32) != (img.width, img.height) {
            return Err(Error::invalid(
                image,
                "image",
                "size",
                format!("{}x{} (from the camera)", ew.round(), eh.round()),
                format!("{}x{}", img.width, img.height),
            ));
        }
    }
    let k = intr(img.width, img.height)?;
    // Composite over black, keep alpha as a fourth channel so it is resampled alike.
    let work = match img.channels {
        4 => {
            let mut d = img.data.clone();
            for p in d.chunks_exact_mut(4) {
                let a = p[3] as u32;
                for c in &mut p[..3] {
                    *c = ((*c as u32 * a + 127) / 255) as u8;
                }
            }
            Image8 {
                data: d,
                ..img.clone()
            }
        }
        2 => {
            let d = img.data.chunks_exact(2).flat_map(|p| {
                let g = ((p[0] as u32 * p[1] as u32 + 127) / 255) as u8;
                [g, g, g, p[1]]
            });
            Image8 {
                channels: 4,
                data: d.collect(),
                ..img.clone()
            }
        }
        _ => Image8 {
            channels: 3,
            data: img.to_rgb(),
            ..img.clone()
        },
    };
    let (ow, oh) = fit_size(img.width, img.height, max_size);
    let (out, k2) = undistort_resize(&work, k, dist, ow, oh);
    let alpha = out.alpha();
    let rgb = out.to_rgb();
    Ok(Frame {
        rgb,
        alpha,
        k: k2,
        size: (ow, oh),
        source_size: (img.width, img.height),
    })
}

/// Imports a transforms.json scene (the file, or the folder holding it).
pub fn import(src: &Path, opts: &ImportOptions) -> Result<(Scene, ImportReport)> {
    let (json_path, frames) = load_transforms(src)?;
    let missing: Vec<String> = frames
        .iter()
        .filter(|f| f.image.is_none())
        .map(|f| f.file_path.clone())
        .collect();
    if !missing.is_empty() && (!opts.skip_missing || missing.len() == frames.len()) {
        return Err(Error::MissingFrames {
            path: json_path,
            total: frames.len(),
            missing,
        });
    }
    let present: Vec<&PoseFrame> = frames.iter().filter(|f| f.image.is_some()).collect();
    let loaded = par_map(&present, opts.threads, |f| {
        let image = f.image.as_deref().unwrap_or(Path::new(""));
        load_frame(
            image,
            f.size,
            |w, h| f.intrinsics(&json_path, w, h),
            f.dist,
            opts.max_size,
        )
    });
    let mut loaded_ok = Vec::with_capacity(loaded.len());
    for r in loaded {
        loaded_ok.push(r?);
    }
    build_scene(
        scene_name_of(src),
        &present
            .iter()
            .map(|f| (f.file_path.clone(), f.world_to_camera()))
            .collect::<Vec<_>>(),
        loaded_ok,
        frames.len(),
        missing,
    )
}

/// Assembles frames of one size into a scene; masks from alpha when every frame has alpha.
pub(crate) fn build_scene(
    name: String,
    poses: &[(String, [[f32; 4]; 4])],
    frames: Vec<Frame>,
    listed: usize,
    missing: Vec<String>,
) -> Result<(Scene, ImportReport)> {
    let first = frames
        .first()
        .map(|f| (f.size, f.source_size))
        .unwrap_or(((1, 1), (1, 1)));
    let (w, h) = first.0;
    let mut scene = Scene::new(name, w, h);
    let all_alpha = frames.iter().all(|f| f.alpha.is_some());
    let mut masks = Vec::new();
    for ((file, w2c), f) in poses.iter().zip(&frames) {
        if f.size != (w, h) {
            return Err(Error::invalid(
                Path::new(file),
                "image",
                "size after import",
                format!("{w}x{h} (all views of a scene share one size)"),
                format!("{}x{}", f.size.0, f.size.1),
            ));
        }
        scene.cameras.push(Camera {
            fx: f.k.fx as f32,
            fy: f.k.fy as f32,
            cx: f.k.cx as f32,
            cy: f.k.cy as f32,
            world_to_camera: *w2c,
        });
        scene.images.extend_from_slice(&f.rgb);
        if all_alpha {
            if let Some(a) = &f.alpha {
                masks.extend(a.iter().map(|&x| (x >= 128) as u8));
            }
        }
    }
    if all_alpha && !frames.is_empty() {
        scene.masks = Some(Masks::U8(masks));
        scene.instance_classes = vec![UNKNOWN_CLASS];
    }
    let report = ImportReport {
        frames_listed: listed,
        frames_imported: frames.len(),
        skipped_missing: missing,
        source_size: first.1,
        output_size: (w, h),
    };
    Ok((scene, report))
}
