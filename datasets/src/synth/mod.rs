//! The synthetic multi-object dataset (SPEC §6.3): 11 object prototypes of distinct shape and
//! texture, 1–7 per scene on a textured table in a room, views on a 360° orbit with elevation
//! jitter, 2×2 supersampling, GT instance masks, class ids, depth and initial points.
//! Everything is a pure function of the seed.

mod math;
mod render;
mod shapes;

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::container::{write_scene, Camera, Masks, Points, Scene};
use crate::dataset::{DatasetMeta, Split};
use crate::error::{Error, Result};
use crate::geom;
use crate::rng::Rng;
use math::V;
use render::{random_layout, render_view, Layout, ViewCam};
pub use shapes::{prototype, ALL_KINDS, NOVEL_PROTOTYPES, PROTOTYPES};

/// Number of object classes of the synthetic dataset.
pub const NUM_CLASSES: usize = 11;

/// Class names in class-id order.
pub fn class_names() -> Vec<String> {
    PROTOTYPES.iter().map(|p| p.name.to_string()).collect()
}

/// Which object kinds a scene draws its objects from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Kinds {
    /// The 11 standard prototypes (class ids 0–10): every training and test set.
    #[default]
    Standard,
    /// The 5 novel kinds (class ids 11–15) alone, which no standard scene holds.
    Novel,
    /// Both (class ids 0–15).
    All,
}

impl Kinds {
    /// The class ids scenes draw from.
    pub fn classes(self) -> std::ops::Range<usize> {
        match self {
            Kinds::Standard => 0..PROTOTYPES.len(),
            Kinds::Novel => PROTOTYPES.len()..ALL_KINDS,
            Kinds::All => 0..ALL_KINDS,
        }
    }

    /// The class names a dataset of these kinds lists (class ids index them): the standard
    /// 11, or all 16 when novel kinds may appear.
    pub fn class_names(self) -> Vec<String> {
        match self {
            Kinds::Standard => class_names(),
            _ => (0..ALL_KINDS)
                .map(|c| prototype(c).name.to_string())
                .collect(),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Kinds::Standard => "standard",
            Kinds::Novel => "novel",
            Kinds::All => "all",
        }
    }
}

impl std::str::FromStr for Kinds {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Kinds, String> {
        match s {
            "standard" => Ok(Kinds::Standard),
            "novel" => Ok(Kinds::Novel),
            "all" => Ok(Kinds::All),
            other => Err(format!(
                "`{other}`: expected `standard` (the 11 training kinds), `novel` (5 kinds no standard scene holds) or `all`"
            )),
        }
    }
}

/// How scenes are generated.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    pub views: u32,
    pub width: u32,
    pub height: u32,
    /// Sub-samples per pixel side (2 → 2×2).
    pub supersample: u32,
    pub min_objects: u32,
    pub max_objects: u32,
    /// Initial points sampled on visible surfaces.
    pub points: u32,
    /// Standard deviation of the noise added to initial points (world units; the table is 2.6
    /// wide).
    pub point_noise: f32,
    /// Worker threads for rendering (0: all available cores).
    pub threads: usize,
    /// The object kinds objects are drawn from.
    pub kinds: Kinds,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            views: 60,
            width: 128,
            height: 128,
            supersample: 2,
            min_objects: 1,
            max_objects: 7,
            points: 10_000,
            point_noise: 0.01,
            threads: 0,
            kinds: Kinds::Standard,
        }
    }
}

/// Seed of the standard scene (with [`SynthConfig::standard`]): the scene `sago-bench fit`
/// times and the fit quality test fits.
pub const STANDARD_SEED: u64 = 11;

impl SynthConfig {
    /// The standard scene's configuration: 60 views of 128×128 and 30 000 initial points,
    /// the Gaussian count the fit benchmark is specified at.
    pub fn standard() -> SynthConfig {
        SynthConfig {
            points: 30_000,
            ..SynthConfig::default()
        }
    }

    /// A small configuration for demos and tests: 8 views of 64×64, 2000 points.
    pub fn small() -> SynthConfig {
        SynthConfig {
            views: 8,
            width: 64,
            height: 64,
            points: 2000,
            ..SynthConfig::default()
        }
    }
}

fn view_cams(rng: &mut Rng, cfg: &SynthConfig) -> Vec<(ViewCam, Camera)> {
    let radius = rng.range(2.3, 2.7);
    let base_el = rng.range(25f64, 40.0).to_radians();
    let az0 = rng.range(0.0, std::f64::consts::TAU);
    let target = [0.0, 0.0, 0.12];
    let fov_x = 42f64.to_radians();
    let fx = 0.5 * cfg.width as f64 / (0.5 * fov_x).tan();
    let step = std::f64::consts::TAU / cfg.views as f64;
    (0..cfg.views)
        .map(|v| {
            let az = az0 + step * v as f64 + rng.range(-0.25, 0.25) * step;
            let el = (base_el + rng.range(-10f64, 10.0).to_radians())
                .clamp(12f64.to_radians(), 65f64.to_radians());
            let eye = geom::add(
                target,
                [
                    radius * el.cos() * az.cos(),
                    radius * el.cos() * az.sin(),
                    radius * el.sin(),
                ],
            );
            let w2c = geom::look_at(eye, target, [0.0, 0.0, 1.0]);
            let cam = Camera {
                fx: fx as f32,
                fy: fx as f32,
                cx: cfg.width as f32 * 0.5,
                cy: cfg.height as f32 * 0.5,
                world_to_camera: w2c,
            };
            // Camera axes in world coordinates are the rows of R.
            let row = |i: usize| V(w2c[i][0], w2c[i][1], w2c[i][2]);
            let vc = ViewCam {
                eye: V(eye[0] as f32, eye[1] as f32, eye[2] as f32),
                axes: [row(0), row(1), row(2)],
                fx: cam.fx,
                fy: cam.fy,
                cx: cam.cx,
                cy: cam.cy,
            };
            (vc, cam)
        })
        .collect()
}

fn threads(cfg: &SynthConfig) -> usize {
    if cfg.threads > 0 {
        cfg.threads
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
}

/// Generates one scene; the result depends only on `seed` and `cfg` (not on the thread count).
pub fn generate_scene(seed: u64, cfg: &SynthConfig) -> Scene {
    generate_named(format!("synth_{seed:016x}"), seed, cfg)
}

fn generate_named(name: String, seed: u64, cfg: &SynthConfig) -> Scene {
    let mut rng = Rng::derive(seed, 1);
    let layout: Layout = random_layout(
        &mut rng,
        cfg.min_objects,
        cfg.max_objects,
        cfg.kinds.classes(),
    );
    let cams = view_cams(&mut Rng::derive(seed, 2), cfg);
    let (w, h) = (cfg.width, cfg.height);
    let px = w as usize * h as usize;
    let v = cams.len();
    let mut images = vec![0u8; v * px * 3];
    let mut masks = vec![0u8; v * px];
    let mut depth = vec![0f32; v * px];
    {
        // Hand out views to workers; each view's output slices are disjoint.
        let work: Vec<_> = images
            .chunks_mut(px * 3)
            .zip(masks.chunks_mut(px))
            .zip(depth.chunks_mut(px))
            .zip(&cams)
            .map(|(((a, b), c), cam)| std::sync::Mutex::new(Some((a, b, c, cam))))
            .collect();
        let next = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..threads(cfg).min(v.max(1)) {
                s.spawn(|| loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(slot) = work.get(i) else { break };
                    let taken = slot.lock().map(|mut g| g.take()).unwrap_or(None);
                    if let Some((rgb, mask, dep, (vc, _))) = taken {
                        render_view(&layout, vc, w, h, cfg.supersample, rgb, mask, dep);
                    }
                });
            }
        });
    }
    let mut scene = Scene::new(name, w, h);
    scene.cameras = cams.iter().map(|(_, c)| *c).collect();
    scene.points = Some(sample_points(
        &mut Rng::derive(seed, 3),
        cfg,
        &cams,
        &images,
        &depth,
    ));
    scene.images = images;
    scene.masks = Some(Masks::U8(masks));
    scene.instance_classes = layout.objects.iter().map(|o| o.class as u32).collect();
    scene.instance_names = layout
        .objects
        .iter()
        .map(|o| prototype(o.class).name.to_string())
        .collect();
    scene.num_classes = Some(cfg.kinds.class_names().len() as u32);
    scene.depth = Some(depth);
    scene
}

/// Back-projects random pixels with known depth (objects, table, floor, wall) and adds noise.
fn sample_points(
    rng: &mut Rng,
    cfg: &SynthConfig,
    cams: &[(ViewCam, Camera)],
    images: &[u8],
    depth: &[f32],
) -> Points {
    let px = cfg.width as usize * cfg.height as usize;
    let mut pts = Points::default();
    let total = cams.len() * px;
    if total == 0 {
        return pts;
    }
    let mut tries = 0usize;
    while pts.xyz.len() < cfg.points as usize && tries < cfg.points as usize * 50 {
        tries += 1;
        let k = rng.below(total as u64) as usize;
        let z = depth[k];
        if z <= 0.0 {
            continue;
        }
        let (v, p) = (k / px, k % px);
        let (i, j) = (p / cfg.width as usize, p % cfg.width as usize);
        let vc = &cams[v].0;
        let xc = (j as f32 + 0.5 - vc.cx) / vc.fx * z;
        let yc = (i as f32 + 0.5 - vc.cy) / vc.fy * z;
        let wp = vc.eye + vc.axes[0] * xc + vc.axes[1] * yc + vc.axes[2] * z;
        let noise = cfg.point_noise as f64;
        pts.xyz.push([
            wp.0 + (rng.normal() * noise) as f32,
            wp.1 + (rng.normal() * noise) as f32,
            wp.2 + (rng.normal() * noise) as f32,
        ]);
        pts.rgb
            .push([images[3 * k], images[3 * k + 1], images[3 * k + 2]]);
    }
    pts
}

/// What [`write_dataset`] generates.
#[derive(Clone, Debug)]
pub struct DatasetSpec {
    pub seed: u64,
    pub train: u32,
    pub test: u32,
    pub scene: SynthConfig,
}

/// Seed of scene `index` of `split` in a dataset generated with `seed`.
pub fn scene_seed(seed: u64, split: Split, index: u32) -> u64 {
    let tag = match split {
        Split::Train => 0x7472_6169_6e00_0000u64,
        Split::Test => 0x7465_7374_0000_0000u64,
    };
    Rng::derive(seed, tag ^ index as u64).next_u64()
}

/// File name of scene `index` of `split`.
pub fn scene_name(split: Split, index: u32) -> String {
    format!("{}_{index:05}", split.dir_name())
}

/// Generates a dataset directory (`dir/{train,test}/*.sago`, `dir/dataset.json`).
/// `progress(done, total)` is called after each scene.
pub fn write_dataset(
    dir: &Path,
    spec: &DatasetSpec,
    mut progress: impl FnMut(usize, usize),
) -> Result<()> {
    let total = (spec.train + spec.test) as usize;
    let mut done = 0;
    let meta = DatasetMeta::new(
        spec.scene.kinds.class_names(),
        spec.scene.width,
        spec.scene.height,
        serde_json::json!({
            "generator": "sago-gen",
            "generator_version": env!("CARGO_PKG_VERSION"),
            "seed": spec.seed,
            "views": spec.scene.views,
            "supersample": spec.scene.supersample,
            "objects": [spec.scene.min_objects, spec.scene.max_objects],
            "kinds": spec.scene.kinds.name(),
            "points": spec.scene.points,
        }),
    );
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create folder", e))?;
    meta.write(dir)?;
    for (split, n) in [(Split::Train, spec.train), (Split::Test, spec.test)] {
        let sub = dir.join(split.dir_name());
        std::fs::create_dir_all(&sub).map_err(|e| Error::io(&sub, "create folder", e))?;
        for i in 0..n {
            let name = scene_name(split, i);
            let scene = generate_named(name.clone(), scene_seed(spec.seed, split, i), &spec.scene);
            write_scene(&sub.join(format!("{name}.sago")), &scene)?;
            done += 1;
            progress(done, total);
        }
    }
    Ok(())
}

/// Distinct colours for instance values in previews (0 = black background).
pub fn palette(i: u16) -> [u8; 3] {
    if i == 0 {
        return [0, 0, 0];
    }
    let h = (i as f32 * 0.618_034).fract();
    let (r, g, b) = hsv(h, 0.75, 0.95);
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

fn hsv(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

/// Writes a contact sheet PNG: up to `max_views` evenly spaced views in columns, RGB on the
/// first row, then instance masks (palette colours) and depth when the scene has them.
pub fn write_preview(path: &Path, scene: &Scene, max_views: usize) -> Result<()> {
    let (w, h) = (scene.width as usize, scene.height as usize);
    let nv = scene.num_views();
    let cols = nv.min(max_views.max(1));
    let rows = 1 + scene.masks.is_some() as usize + scene.depth.is_some() as usize;
    let (sw, sh) = (cols * w, rows * h);
    let mut sheet = vec![0u8; sw * sh * 3];
    let px = w * h;
    let dmax = scene
        .depth
        .as_ref()
        .map_or(1.0, |d| d.iter().cloned().fold(0.0f32, f32::max).max(1e-6));
    for c in 0..cols {
        let v = c * nv / cols;
        for i in 0..h {
            for j in 0..w {
                let p = v * px + i * w + j;
                let rgb = [
                    scene.images[3 * p],
                    scene.images[3 * p + 1],
                    scene.images[3 * p + 2],
                ];
                let m = scene.masks.as_ref().map_or([0; 3], |m| palette(m.get(p)));
                let d = scene.depth.as_ref().map_or(0, |d| {
                    if d[p] > 0.0 {
                        (255.0 * (1.0 - d[p] / dmax)) as u8
                    } else {
                        0
                    }
                });
                let mut tiles = vec![rgb];
                if scene.masks.is_some() {
                    tiles.push(m);
                }
                if scene.depth.is_some() {
                    tiles.push([d, d, d]);
                }
                for (r, val) in tiles.iter().enumerate() {
                    let o = ((r * h + i) * sw + c * w + j) * 3;
                    sheet[o..o + 3].copy_from_slice(val);
                }
            }
        }
    }
    crate::image_io::write_png(path, sw as u32, sh as u32, 3, &sheet)
}
