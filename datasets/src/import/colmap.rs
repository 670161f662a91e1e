//! COLMAP sparse models (`cameras`, `images`, `points3D`, as `.bin` or `.txt`) with their image
//! folder. COLMAP poses are world-to-camera in OpenCV axes already; SfM points become the
//! scene's initial points. Camera models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL and
//! OPENCV are supported (distortion is removed on import).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::nerf::{build_scene, load_frame};
use super::{check_rotation, par_map, scene_name_of, ImportOptions, ImportReport};
use crate::container::{Points, Scene};
use crate::error::{Error, Result};
use crate::geom;
use crate::image_io::Intrinsics;

/// A COLMAP camera, reduced to pinhole + OpenCV distortion.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: String,
    pub width: u32,
    pub height: u32,
    pub k: Intrinsics,
    /// k1, k2, p1, p2.
    pub dist: [f64; 4],
}

/// A registered COLMAP image.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// Rotation quaternion (w, x, y, z) and translation, world → camera.
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
}

/// A sparse model.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: HashMap<u32, ColmapCamera>,
    pub images: Vec<ColmapImage>,
    pub points: Points,
}

/// Parameter counts of COLMAP's camera models, by model id.
const MODELS: [(&str, usize); 11] = [
    ("SIMPLE_PINHOLE", 3),
    ("PINHOLE", 4),
    ("SIMPLE_RADIAL", 4),
    ("RADIAL", 5),
    ("OPENCV", 8),
    ("OPENCV_FISHEYE", 8),
    ("FULL_OPENCV", 12),
    ("FOV", 5),
    ("SIMPLE_RADIAL_FISHEYE", 4),
    ("RADIAL_FISHEYE", 5),
    ("THIN_PRISM_FISHEYE", 12),
];

fn camera_from_params(
    path: &Path,
    id: u32,
    model: &str,
    width: u64,
    height: u64,
    p: &[f64],
) -> Result<ColmapCamera> {
    let what = format!("camera {id}");
    let (k, dist) = match (model, p) {
        ("SIMPLE_PINHOLE", &[f, cx, cy]) => (
            Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
            },
            [0.0; 4],
        ),
        ("PINHOLE", &[fx, fy, cx, cy]) => (Intrinsics { fx, fy, cx, cy }, [0.0; 4]),
        ("SIMPLE_RADIAL", &[f, cx, cy, k1]) => (
            Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
            },
            [k1, 0.0, 0.0, 0.0],
        ),
        ("RADIAL", &[f, cx, cy, k1, k2]) => (
            Intrinsics {
                fx: f,
                fy: f,
                cx,
                cy,
            },
            [k1, k2, 0.0, 0.0],
        ),
        ("OPENCV", &[fx, fy, cx, cy, k1, k2, p1, p2]) => {
            (Intrinsics { fx, fy, cx, cy }, [k1, k2, p1, p2])
        }
        (m, _)
            if MODELS.iter().any(|(n, _)| *n == m)
                && !matches!(
                    m,
                    "SIMPLE_PINHOLE" | "PINHOLE" | "SIMPLE_RADIAL" | "RADIAL" | "OPENCV"
                ) =>
        {
            return Err(Error::invalid(
                path,
                &what,
                "model",
                "SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV",
                m,
            ))
        }
        (m, p) => {
            let want = MODELS.iter().find(|(n, _)| *n == m).map(|(_, c)| *c);
            return Err(match want {
                Some(c) => Error::invalid(
                    path,
                    &what,
                    "params",
                    format!("{c} parameters for {m}"),
                    p.len(),
                ),
                None => Error::invalid(path, &what, "model", "a COLMAP camera model name", m),
            });
        }
    };
    let max = crate::container::MAX_SIDE as u64;
    if width == 0 || height == 0 || width > max || height > max {
        return Err(Error::invalid(
            path,
            &what,
            "size",
            format!("sides in 1..={max}"),
            format!("{width}x{height}"),
        ));
    }
    if ![k.fx, k.fy, k.cx, k.cy].iter().all(|x| x.is_finite())
        || k.fx <= 0.0
        || k.fy <= 0.0
        || dist.iter().any(|x| !x.is_finite())
    {
        return Err(Error::invalid(
            path,
            &what,
            "params",
            "finite values with positive focal lengths",
            format!("{p:?}"),
        ));
    }
    Ok(ColmapCamera {
        id,
        model: model.to_string(),
        width: width as u32,
        height: height as u32,
        k,
        dist,
    })
}

/// Bounds-checked little-endian reader over a binary model file.
struct Bin<'a> {
    path: &'a Path,
    b: &'a [u8],
    at: usize,
}

impl<'a> Bin<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let Some(end) = end else {
            return Err(Error::Truncated {
                path: self.path.to_path_buf(),
                what: what.to_string(),
                start: self.at as u64,
                end: (self.at as u64).saturating_add(n as u64),
                len: self.b.len() as u64,
            });
        };
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().unwrap_or([0; 8]),
        ))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(
            self.take(4, what)?.try_into().unwrap_or([0; 4]),
        ))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(
            self.take(8, what)?.try_into().unwrap_or([0; 8]),
        ))
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    /// A count whose records need at least `record` bytes each (guards against huge counts).
    fn count(&mut self, record: usize, what: &str) -> Result<usize> {
        let n = self.u64(what)?;
        let left = (self.b.len() - self.at) as u64;
        if n.saturating_mul(record as u64) > left {
            return Err(Error::Truncated {
                path: self.path.to_path_buf(),
                what: format!("{what} ({n} records of ≥ {record} bytes)"),
                start: self.at as u64,
                end: (self.at as u64).saturating_add(n.saturating_mul(record as u64)),
                len: self.b.len() as u64,
            });
        }
        Ok(n as usize)
    }
    fn cstr(&mut self, what: &str) -> Result<String> {
        let rest = &self.b[self.at..];
        let Some(n) = rest.iter().position(|&c| c == 0) else {
            return Err(Error::Truncated {
                path: self.path.to_path_buf(),
                what: format!("{what} (no terminating NUL)"),
                start: self.at as u64,
                end: self.b.len() as u64 + 1,
                len: self.b.len() as u64,
            });
        };
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.at += n + 1;
        Ok(s)
    }
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, "read", e))
}

fn id32(path: &Path, what: &str, v: i64) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::invalid(path, what, "id", "a non-negative 32-bit id", v))
}

fn read_cameras_bin(path: &Path) -> Result<HashMap<u32, ColmapCamera>> {
    let b = read(path)?;
    let mut r = Bin { path, b: &b, at: 0 };
    let n = r.count(24, "number of cameras")?;
    let mut out = HashMap::new();
    for i in 0..n {
        let what = format!("camera record {i}");
        let id = id32(path, &what, r.i32(&what)? as i64)?;
        let model_id = r.i32(&what)?;
        let (width, height) = (r.u64(&what)?, r.u64(&what)?);
        let Some(&(model, np)) = usize::try_from(model_id).ok().and_then(|m| MODELS.get(m)) else {
            return Err(Error::invalid(path, &what, "model_id", "0..=10", model_id));
        };
        let params = (0..np).map(|_| r.f64(&what)).collect::<Result<Vec<_>>>()?;
        out.insert(
            id,
            camera_from_params(path, id, model, width, height, &params)?,
        );
    }
    Ok(out)
}

fn read_images_bin(path: &Path) -> Result<Vec<ColmapImage>> {
    let b = read(path)?;
    let mut r = Bin { path, b: &b, at: 0 };
    let n = r.count(64 + 1 + 8, "number of images")?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let what = format!("image record {i}");
        let id = id32(path, &what, r.i32(&what)? as i64)?;
        let q = [r.f64(&what)?, r.f64(&what)?, r.f64(&what)?, r.f64(&what)?];
        let t = [r.f64(&what)?, r.f64(&what)?, r.f64(&what)?];
        let camera_id = id32(path, &what, r.i32(&what)? as i64)?;
        let name = r.cstr(&what)?;
        let np = r.count(24, &format!("{what}: number of 2D points"))?;
        r.take(np * 24, &format!("{what}: 2D points"))?;
        out.push(ColmapImage {
            id,
            qvec: q,
            tvec: t,
            camera_id,
            name,
        });
    }
    Ok(out)
}

fn read_points_bin(path: &Path) -> Result<Points> {
    let b = read(path)?;
    let mut r = Bin { path, b: &b, at: 0 };
    let n = r.count(43 + 8, "number of points")?;
    let mut pts = Points::default();
    for i in 0..n {
        let what = format!("point record {i}");
        r.u64(&what)?;
        let p = [r.f64(&what)?, r.f64(&what)?, r.f64(&what)?];
        let c = [r.u8(&what)?, r.u8(&what)?, r.u8(&what)?];
        r.f64(&what)?;
        let track = r.count(8, &format!("{what}: track length"))?;
        r.take(track * 8, &format!("{what}: track"))?;
        pts.xyz.push([p[0] as f32, p[1] as f32, p[2] as f32]);
        pts.rgb.push(c);
    }
    Ok(pts)
}

/// Non-comment lines of a text model, with their 1-based line numbers.
fn text_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    let b = read(path)?;
    let s = String::from_utf8(b).map_err(|e| Error::parse(path, "text", e))?;
    Ok(s.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim_start().starts_with('#'))
        .map(|(i, l)| (i + 1, l.to_string()))
        .collect())
}

fn field<T: std::str::FromStr>(
    path: &Path,
    line: usize,
    tok: Option<&str>,
    name: &str,
) -> Result<T> {
    let tok =
        tok.ok_or_else(|| Error::parse(path, format!("line {line}"), format!("missing {name}")))?;
    tok.parse().map_err(|_| {
        Error::parse(
            path,
            format!("line {line}"),
            format!("{name}: cannot parse {tok:?}"),
        )
    })
}

fn read_cameras_txt(path: &Path) -> Result<HashMap<u32, ColmapCamera>> {
    let mut out = HashMap::new();
    for (ln, l) in text_lines(path)? {
        let mut t = l.split_whitespace();
        let Some(first) = t.next() else { continue };
        let id: u32 = field(path, ln, Some(first), "CAMERA_ID")?;
        let model: String = field(path, ln, t.next(), "MODEL")?;
        let w: u64 = field(path, ln, t.next(), "WIDTH")?;
        let h: u64 = field(path, ln, t.next(), "HEIGHT")?;
        let params = t
            .map(|x| field(path, ln, Some(x), "PARAMS"))
            .collect::<Result<Vec<f64>>>()?;
        out.insert(id, camera_from_params(path, id, &model, w, h, &params)?);
    }
    Ok(out)
}

fn read_images_txt(path: &Path) -> Result<Vec<ColmapImage>> {
    // Image lines alternate with (possibly empty) 2D-point lines.
    let b = read(path)?;
    let s = String::from_utf8(b).map_err(|e| Error::parse(path, "text", e))?;
    let mut out = Vec::new();
    let mut expect_points = false;
    for (i, l) in s.lines().enumerate() {
        let ln = i + 1;
        if l.trim_start().starts_with('#') {
            continue;
        }
        if expect_points {
            expect_points = false;
            continue;
        }
        if l.trim().is_empty() {
            continue;
        }
        let mut t = l.split_whitespace();
        let id: u32 = field(path, ln, t.next(), "IMAGE_ID")?;
        let mut q = [0.0; 4];
        for (k, n) in ["QW", "QX", "QY", "QZ"].iter().enumerate() {
            q[k] = field(path, ln, t.next(), n)?;
        }
        let mut tv = [0.0; 3];
        for (k, n) in ["TX", "TY", "TZ"].iter().enumerate() {
            tv[k] = field(path, ln, t.next(), n)?;
        }
        let camera_id: u32 = field(path, ln, t.next(), "CAMERA_ID")?;
        let name: String = field(path, ln, t.next(), "NAME")?;
        out.push(ColmapImage {
            id,
            qvec: q,
            tvec: tv,
            camera_id,
            name,
        });
        expect_points = true;
    }
    Ok(out)
}

fn read_points_txt(path: &Path) -> Result<Points> {
    let mut pts = Points::default();
    for (ln, l) in text_lines(path)? {
        let mut t = l.split_whitespace();
        if t.next().is_none() {
            continue;
        }
        let p: Vec<f64> = (0..3)
            .map(|k| field(path, ln, t.next(), ["X", "Y", "Z"][k]))
            .collect::<Result<_>>()?;
        let c: Vec<u8> = (0..3)
            .map(|k| field(path, ln, t.next(), ["R", "G", "B"][k]))
            .collect::<Result<_>>()?;
        pts.xyz.push([p[0] as f32, p[1] as f32, p[2] as f32]);
        pts.rgb.push([c[0], c[1], c[2]]);
    }
    Ok(pts)
}

/// The sparse model folder: `src` itself, `src/sparse/0` or `src/sparse`, whichever holds a
/// cameras file.
pub fn find_model_dir(src: &Path) -> Option<PathBuf> {
    [src.to_path_buf(), src.join("sparse/0"), src.join("sparse")]
        .into_iter()
        .find(|d| d.join("cameras.bin").is_file() || d.join("cameras.txt").is_file())
}

/// Reads a sparse model (binary files preferred when both exist). `points3D` is optional.
pub fn read_model(dir: &Path) -> Result<ColmapModel> {
    let bin = dir.join("cameras.bin").is_file();
    let f = |stem: &str| dir.join(format!("{stem}.{}", if bin { "bin" } else { "txt" }));
    for stem in ["cameras", "images"] {
        if !f(stem).is_file() {
            return Err(Error::Missing {
                path: f(stem),
                what: format!("COLMAP {stem} file"),
            });
        }
    }
    let (cameras, images) = if bin {
        (
            read_cameras_bin(&f("cameras"))?,
            read_images_bin(&f("images"))?,
        )
    } else {
        (
            read_cameras_txt(&f("cameras"))?,
            read_images_txt(&f("images"))?,
        )
    };
    let pp = f("points3D");
    let points = match (pp.is_file(), bin) {
        (false, _) => Points::default(),
        (true, true) => read_points_bin(&pp)?,
        (true, false) => read_points_txt(&pp)?,
    };
    if let Some(i) = points
        .xyz
        .iter()
        .position(|p| p.iter().any(|x| !x.is_finite()))
    {
        return Err(Error::invalid(
            &pp,
            format!("point {i}"),
            "xyz",
            "finite coordinates",
            format!("{:?}", points.xyz[i]),
        ));
    }
    Ok(ColmapModel {
        cameras,
        images,
        points,
    })
}

impl ColmapImage {
    /// World-to-camera (OpenCV axes, as COLMAP stores it), after checking the quaternion.
    pub fn world_to_camera(&self, path: &Path) -> Result<[[f32; 4]; 4]> {
        let what = format!("image {} ({})", self.id, self.name);
        let n = self.qvec.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 || self.tvec.iter().any(|x| !x.is_finite()) {
            return Err(Error::invalid(
                path,
                &what,
                "qvec / tvec",
                "a finite unit quaternion and finite translation",
                format!("{:?} {:?}", self.qvec, self.tvec),
            ));
        }
        let r = geom::quat_to_mat(self.qvec);
        check_rotation(path, &what, &r)?;
        Ok(geom::w2c_from_rt(&r, self.tvec))
    }
}

/// Imports a COLMAP reconstruction. `src` is the model folder or a folder with `sparse/0`;
/// images are looked up in `images` (default `src/images`).
pub fn import(
    src: &Path,
    images: Option<&Path>,
    opts: &ImportOptions,
) -> Result<(Scene, ImportReport)> {
    let dir = find_model_dir(src).ok_or_else(|| Error::Missing {
        path: src.to_path_buf(),
        what: "a COLMAP model (cameras.bin or cameras.txt in ., sparse/0 or sparse)".into(),
    })?;
    let model = read_model(&dir)?;
    let image_dir = images
        .map(Path::to_path_buf)
        .unwrap_or_else(|| src.join("images"));
    let mut imgs = model.images.clone();
    imgs.sort_by(|a, b| a.name.cmp(&b.name));
    if imgs.is_empty() {
        return Err(Error::invalid(
            &dir,
            "images",
            "registered images",
            "at least one",
            0,
        ));
    }
    let images_file = dir.join(if dir.join("images.bin").is_file() {
        "images.bin"
    } else {
        "images.txt"
    });
    let mut poses = Vec::new();
    let mut cams = Vec::new();
    for im in &imgs {
        let cam = model.cameras.get(&im.camera_id).ok_or_else(|| {
            Error::invalid(
                &images_file,
                format!("image {} ({})", im.id, im.name),
                "camera_id",
                "the id of a camera in the cameras file",
                im.camera_id,
            )
        })?;
        poses.push((
            im.name.clone(),
            im.world_to_camera(&images_file)?,
            image_dir.join(&im.name),
        ));
        cams.push(cam.clone());
    }
    let missing: Vec<String> = poses
        .iter()
        .filter(|p| !p.2.is_file())
        .map(|p| p.0.clone())
        .collect();
    if !missing.is_empty() && (!opts.skip_missing || missing.len() == poses.len()) {
        return Err(Error::MissingFrames {
            path: image_dir,
            total: poses.len(),
            missing,
        });
    }
    let keep: Vec<usize> = (0..poses.len()).filter(|&i| poses[i].2.is_file()).collect();
    let loaded = par_map(&keep, opts.threads, |&i| {
        let c = &cams[i];
        load_frame(
            &poses[i].2,
            (Some(c.width as f64), Some(c.height as f64)),
            |_, _| Ok(c.k),
            c.dist,
            opts.max_size,
        )
    });
    let frames = loaded.into_iter().collect::<Result<Vec<_>>>()?;
    let kept_poses: Vec<(String, [[f32; 4]; 4])> = keep
        .iter()
        .map(|&i| (poses[i].0.clone(), poses[i].1))
        .collect();
    let (mut scene, report) = build_scene(
        scene_name_of(src),
        &kept_poses,
        frames,
        poses.len(),
        missing,
    )?;
    if !model.points.xyz.is_empty() {
        scene.points = Some(model.points);
    }
    Ok((scene, report))
}
