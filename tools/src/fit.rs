//! Per-scene optimisation on the device: Gaussians with identity features fitted to one
//! scene's views with the photometric loss and the identity feature loss against a
//! codebook target (SPEC §1), Adam per parameter group (SPEC §4 learning rates), all on
//! the device. Each iteration is two recorded programs, reused across iterations: the
//! forward + losses + backward of one view (its 8-byte read-back tells whether the
//! intersection lists overflowed, in which case they grow and the view is redone), then
//! the Adam updates (their NaN flags stop the fit naming the group).
//!
//! Not yet here (see the issue notes): densification, opacity reset, the 3D regulariser,
//! GOLD supervision, checkpoints and `--resume`, TOML configuration.

use std::path::Path;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use sago_engine::loss::{FeatureLoss, LossWeights, PhotometricLoss};
use sago_engine::metrics::{label_metrics, psnr, ssim, LabelOptions};
use sago_engine::optim::{record_adam, AdamConfig, AdamHyper, AdamState, AdamStep};
use sago_engine::raster::{
    record_render_ids, Camera, FrameBuffers, GaussianBuffers, GaussiansHost, GradBuffers,
    ParamGrads, Precision, Rasterizer, BACKGROUND_ID,
};
use sago_engine::{Buffer, Context, MemoryLocation, Program, ReadBack, Recording};

const SH_C0: f32 = 0.282_094_8;

/// How identity features are parameterised (SPEC §1.4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Identity {
    /// D-dimensional features, the paper's parameterisation.
    Full,
    /// C coefficients in an orthonormal basis of the codebook's span (rendered as C channels).
    Span,
}

/// What supervises the identity features.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Supervision {
    /// GT instance masks and class ids with a fixed random codebook (testing the engine only).
    Oracle,
    /// None: colour only, no identity features (e.g. real photos without masks).
    None,
}

/// Every fit setting, with SPEC §4 defaults; saved with each run. A TOML file may set any
/// subset; unknown keys are refused.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitConfig {
    pub iterations: u32,
    pub supervision: Supervision,
    pub seed: u64,
    pub identity: Identity,
    /// D, the identity feature width (the codebook's width).
    pub feature_dim: usize,
    /// C for the oracle codebook (at least the number of classes in the scene).
    pub codes: usize,
    pub lambda_feature: f64,
    pub loss: LossWeights,
    pub adam: AdamConfig,
    pub lr_position_init: f64,
    pub lr_position_final: f64,
    pub lr_sh_dc: f64,
    pub lr_sh_rest: f64,
    pub lr_opacity: f64,
    pub lr_scaling: f64,
    pub lr_rotation: f64,
    pub lr_feature: f64,
    pub sh_degree_max: u32,
    pub sh_degree_interval: u32,
    pub random_init_points: usize,
    /// Skip the Adam update of Gaussians not visible in the iteration's view.
    pub selective_adam: bool,
    /// Iterations between checkpoints (0: only at the end and on interruption).
    pub checkpoint_interval: u32,
    pub init_opacity: f64,
    pub feature_init_std: f64,
}

impl FitConfig {
    /// Reads a TOML configuration (any subset of the fields; the rest keep their defaults).
    pub fn from_toml_file(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            iterations: 30_000,
            supervision: Supervision::Oracle,
            seed: 0,
            identity: Identity::Full,
            feature_dim: 122,
            codes: 11,
            lambda_feature: 1.0,
            loss: LossWeights::default(),
            adam: AdamConfig::default(),
            lr_position_init: 1.6e-4,
            lr_position_final: 1.6e-6,
            lr_sh_dc: 2.5e-3,
            lr_sh_rest: 1.25e-4,
            lr_opacity: 0.025,
            lr_scaling: 0.005,
            lr_rotation: 0.001,
            lr_feature: 2.5e-3,
            sh_degree_max: 3,
            sh_degree_interval: 1000,
            random_init_points: 100_000,
            selective_adam: false,
            checkpoint_interval: 1000,
            init_opacity: 0.1,
            feature_init_std: 0.1,
        }
    }
}

/// What a fit reports (the run.json fields it can fill).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FitSummary {
    pub iterations: u32,
    pub num_gaussians: usize,
    pub seconds: f64,
    pub iters_per_s: f64,
    pub psnr: f64,
    pub ssim: f64,
    pub fg_ari: Option<f64>,
    pub ari_a: Option<f64>,
    pub fg_ami: Option<f64>,
    pub ami_a: Option<f64>,
    pub miou: Option<f64>,
    pub final_loss: f64,
}

/// Initial points: positions and RGB8 colours.
pub type InitPoints = (Vec<[f32; 3]>, Vec<[u8; 3]>);

/// A scene's views and supervision, ready for the device.
pub struct FitScene {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub cameras: Vec<Camera>,
    /// RGB8 per view, [H][W][3].
    pub images: Vec<Vec<u8>>,
    /// GT instance ids per view (0 = background), when present.
    pub instances: Option<Vec<Vec<u32>>>,
    /// Class of instance id k + 1.
    pub instance_classes: Vec<u32>,
    pub points: Option<InitPoints>,
}

impl FitScene {
    pub fn from_file(s: &sago_datasets::SceneFile, name: &str) -> Result<Self, String> {
        let (w, h) = (s.width(), s.height());
        let cameras = crate::cameras::scene_cameras(s);
        let images = (0..s.num_views()).map(|v| s.image(v).to_vec()).collect();
        let instances = (0..s.num_views())
            .map(|v| {
                s.mask(v).map(|m| match m {
                    sago_datasets::MaskRef::U8(d) => d.iter().map(|&x| x as u32).collect(),
                    sago_datasets::MaskRef::U16(d) => d.iter().map(|&x| x as u32).collect(),
                })
            })
            .collect::<Option<Vec<Vec<u32>>>>();
        Ok(FitScene {
            name: name.to_string(),
            width: w,
            height: h,
            cameras,
            images,
            instances,
            instance_classes: s.instance_classes().map(|c| c.to_vec()).unwrap_or_default(),
            points: s.points().map(|p| (p.xyz.to_vec(), p.rgb.to_vec())),
        })
    }
}

/// Mean distance to the 3 nearest other points, by a uniform grid (initial scales).
fn knn3_mean_dist(pts: &[[f32; 3]]) -> Vec<f32> {
    let n = pts.len();
    if n < 2 {
        return vec![0.01; n];
    }
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in pts {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let vol: f32 = (0..3).map(|k| (hi[k] - lo[k]).max(1e-6)).product();
    let cell = (vol / n as f32 * 2.0).cbrt().max(1e-6);
    let key =
        |p: &[f32; 3]| -> [i32; 3] { std::array::from_fn(|k| ((p[k] - lo[k]) / cell) as i32) };
    let mut grid: std::collections::HashMap<[i32; 3], Vec<u32>> = std::collections::HashMap::new();
    for (i, p) in pts.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i as u32);
    }
    pts.iter()
        .enumerate()
        .map(|(i, p)| {
            let c = key(p);
            let mut best = [f32::INFINITY; 3];
            let mut ring = 1;
            loop {
                for dx in -ring..=ring {
                    for dy in -ring..=ring {
                        for dz in -ring..=ring {
                            if let Some(list) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                                for &j in list {
                                    if j as usize == i {
                                        continue;
                                    }
                                    let q = pts[j as usize];
                                    let d2 = (0..3).map(|k| (q[k] - p[k]).powi(2)).sum::<f32>();
                                    if d2 < best[2] {
                                        best[2] = d2;
                                        best.sort_by(|a, b| a.total_cmp(b));
                                    }
                                }
                            }
                        }
                    }
                }
                // Points beyond the searched cube are farther than ring · cell.
                if best[2] <= (ring as f32 * cell).powi(2) || ring > 8 {
                    break;
                }
                ring += 1;
            }
            let found: Vec<f32> = best.iter().copied().filter(|d| d.is_finite()).collect();
            if found.is_empty() {
                cell
            } else {
                (found.iter().sum::<f32>() / found.len() as f32)
                    .sqrt()
                    .max(1e-7)
            }
        })
        .collect()
}

/// Orthonormal basis (rows) of the span of the codebook's rows, by Gram–Schmidt.
fn span_basis(codebook: &[f32], c: usize, d: usize) -> Vec<Vec<f64>> {
    let mut basis: Vec<Vec<f64>> = vec![];
    for r in 0..c {
        let mut v: Vec<f64> = codebook[r * d..(r + 1) * d]
            .iter()
            .map(|&x| x as f64)
            .collect();
        for b in &basis {
            let dot: f64 = v.iter().zip(b).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(b).for_each(|(a, b)| *a -= dot * b);
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > 1e-9 {
            basis.push(v.into_iter().map(|x| x / n).collect());
        }
    }
    basis
}

/// The state a fit can continue from: parameters and Adam moments of every group, at the
/// end of `iteration`. Stored as `SAGOCKPT`, a u32 version, a u32 JSON header length, the
/// header (iteration, sizes, array names and lengths) and the f32 arrays, little-endian;
/// written atomically.
#[derive(Clone, Debug, Default)]
pub struct Checkpoint {
    pub iteration: u32,
    pub gaussians: usize,
    pub channels: usize,
    pub sh_degree: u32,
    /// (name, values): the six parameter groups, then `m.GROUP` and `v.GROUP`.
    pub arrays: Vec<(String, Vec<f32>)>,
}

const CHECKPOINT_MAGIC: &[u8; 8] = b"SAGOCKPT";
pub const CHECKPOINT_FILE: &str = "checkpoint.sagockpt";

impl Checkpoint {
    fn array(&self, name: &str) -> Result<&[f32], String> {
        self.arrays
            .iter()
            .find(|a| a.0 == name)
            .map(|a| &a.1[..])
            .ok_or_else(|| format!("checkpoint has no array `{name}`"))
    }

    pub fn write(&self, path: &Path) -> Result<(), String> {
        let header = serde_json::json!({
            "iteration": self.iteration,
            "gaussians": self.gaussians,
            "channels": self.channels,
            "sh_degree": self.sh_degree,
            "arrays": self.arrays.iter().map(|(n, v)| serde_json::json!({"name": n, "len": v.len()})).collect::<Vec<_>>(),
        })
        .to_string();
        let mut out = CHECKPOINT_MAGIC.to_vec();
        out.extend_from_slice(&1u32.to_le_bytes());
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        for (_, v) in &self.arrays {
            out.extend_from_slice(bytemuck::cast_slice(v));
        }
        crate::write_atomic(path, &out).map_err(|e| format!("{}: {e}", path.display()))
    }

    pub fn read(path: &Path) -> Result<Self, String> {
        let b = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let bad = |m: &str| format!("{}: not a readable checkpoint ({m})", path.display());
        if b.len() < 16 || &b[..8] != CHECKPOINT_MAGIC {
            return Err(bad("bad magic"));
        }
        let version = u32::from_le_bytes(b[8..12].try_into().unwrap());
        if version != 1 {
            return Err(bad(&format!("version {version}, expected 1")));
        }
        let hlen = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(
            b.get(16..16 + hlen)
                .ok_or_else(|| bad("truncated header"))?,
        )
        .map_err(|e| bad(&e.to_string()))?;
        let num = |k: &str| {
            header[k]
                .as_u64()
                .ok_or_else(|| bad(&format!("header field `{k}`")))
        };
        let mut ck = Checkpoint {
            iteration: num("iteration")? as u32,
            gaussians: num("gaussians")? as usize,
            channels: num("channels")? as usize,
            sh_degree: num("sh_degree")? as u32,
            arrays: vec![],
        };
        let mut o = 16 + hlen;
        for a in header["arrays"]
            .as_array()
            .ok_or_else(|| bad("no arrays"))?
        {
            let name = a["name"]
                .as_str()
                .ok_or_else(|| bad("array name"))?
                .to_string();
            let len = a["len"].as_u64().ok_or_else(|| bad("array length"))? as usize;
            let bytes = b
                .get(o..o + 4 * len)
                .ok_or_else(|| bad(&format!("array `{name}` is truncated")))?;
            ck.arrays.push((name, bytemuck::pod_collect_to_vec(bytes)));
            o += 4 * len;
        }
        Ok(ck)
    }
}

struct Device {
    raster: Rasterizer,
    out: FrameBuffers,
    g2: GradBuffers,
    g3: ParamGrads,
    photo: PhotometricLoss,
    feat: FeatureLoss,
    d_rgb: Buffer,
    d_feat: Buffer,
}

/// Fits `scene` and writes the run into `out`. `progress(iteration, loss)` is called now and
/// then.
pub fn fit(
    ctx: &Context,
    scene: &FitScene,
    cfg: &FitConfig,
    out: &Path,
    resume: Option<&Checkpoint>,
    stop: &std::sync::atomic::AtomicBool,
    mut progress: impl FnMut(u32, f64),
) -> Result<FitSummary, String> {
    fit_with_stats(ctx, scene, cfg, out, resume, stop, |s| {
        progress(s.iteration, s.loss)
    })
}

/// What [`fit_with_stats`] reports every 50 iterations (and at the last one).
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct IterStats {
    pub iteration: u32,
    /// Photometric + identity loss of the iteration's view.
    pub loss: f64,
    /// PSNR (dB) of the iteration's render of its view (before that iteration's update).
    pub psnr: f64,
}

/// [`fit`], reporting [`IterStats`] (loss and the training view's PSNR) now and then.
pub fn fit_with_stats(
    ctx: &Context,
    scene: &FitScene,
    cfg: &FitConfig,
    out: &Path,
    resume: Option<&Checkpoint>,
    stop: &std::sync::atomic::AtomicBool,
    mut progress: impl FnMut(IterStats),
) -> Result<FitSummary, String> {
    let e = |e: sago_engine::Error| e.to_string();
    let t0 = Instant::now();
    let views = scene.cameras.len();
    if views == 0 {
        return Err(format!("scene {}: no views", scene.name));
    }
    let (w, h) = (scene.width, scene.height);
    let px = (w * h) as usize;
    let rgb_only = cfg.supervision == Supervision::None;
    let no_instances: Vec<Vec<u32>>;
    let instances = if rgb_only {
        no_instances = vec![vec![0; px]; views];
        &no_instances
    } else {
        scene.instances.as_ref().ok_or_else(|| {
            format!(
                "scene {}: oracle supervision needs GT instance masks, and it has none \
                 (use supervision none for colour only)",
                scene.name
            )
        })?
    };
    let k_inst = scene.instance_classes.len();
    let max_class = scene.instance_classes.iter().copied().max().unwrap_or(0) as usize;
    let codes = cfg.codes.max(max_class + 1);
    let d_full = cfg.feature_dim;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.seed);
    // The oracle codebook: fixed, random, C × D (SPEC: for testing the engine only).
    let codebook: Vec<f32> = {
        let mut r = rand_pcg::Pcg64::seed_from_u64(0x5a60_c0de);
        (0..codes * d_full)
            .map(|_| r.gen_range(-1.0f32..1.0))
            .collect()
    };
    let basis = span_basis(&codebook, codes, d_full);
    let (channels, render_codebook): (usize, Vec<f32>) = match cfg.identity {
        _ if rgb_only => (0, vec![0.0]),
        Identity::Full => (d_full, codebook.clone()),
        Identity::Span => {
            let r = basis.len();
            let mut a = vec![0f32; codes * r];
            for c in 0..codes {
                for (j, b) in basis.iter().enumerate() {
                    a[c * r + j] = (0..d_full)
                        .map(|k| b[k] * codebook[c * d_full + k] as f64)
                        .sum::<f64>() as f32;
                }
            }
            (r, a)
        }
    };

    // Initial Gaussians.
    let centres: Vec<[f32; 3]> = scene
        .cameras
        .iter()
        .map(|c| {
            let v = &c.viewmat;
            std::array::from_fn(|k| -(v[0][k] * v[0][3] + v[1][k] * v[1][3] + v[2][k] * v[2][3]))
        })
        .collect();
    let mean_c: [f32; 3] =
        std::array::from_fn(|k| centres.iter().map(|c| c[k]).sum::<f32>() / views as f32);
    let extent = 1.1
        * centres
            .iter()
            .map(|c| {
                (0..3)
                    .map(|k| (c[k] - mean_c[k]).powi(2))
                    .sum::<f32>()
                    .sqrt()
            })
            .fold(0.0f32, f32::max)
            .max(1e-3);
    let (xyz, rgb): (Vec<[f32; 3]>, Vec<[u8; 3]>) = match &scene.points {
        Some((x, c)) if !x.is_empty() => (x.clone(), c.clone()),
        _ => {
            let n = cfg.random_init_points;
            let x = (0..n)
                .map(|_| std::array::from_fn(|k| mean_c[k] + rng.gen_range(-0.5..0.5) * extent))
                .collect();
            let c = (0..n).map(|_| [rng.gen(), rng.gen(), rng.gen()]).collect();
            (x, c)
        }
    };
    let n = xyz.len();
    // A resumed fit replaces these initial values with the checkpoint's.
    let dists = if resume.is_some() {
        vec![1.0; xyz.len()]
    } else {
        knn3_mean_dist(&xyz)
    };
    let deg = cfg.sh_degree_max.min(3);
    let k = ((deg + 1) * (deg + 1)) as usize;
    let mut g = GaussiansHost {
        means: xyz,
        log_scales: dists.iter().map(|d| [d.ln(); 3]).collect(),
        quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
        opacity_logits: vec![(cfg.init_opacity / (1.0 - cfg.init_opacity)).ln() as f32; n],
        sh_degree: deg,
        sh: vec![0.0; n * k * 3],
        channels,
        features: (0..n * channels)
            .map(|_| rng.gen_range(-1.0f32..1.0) * cfg.feature_init_std as f32)
            .collect(),
    };
    for (i, c) in rgb.iter().enumerate() {
        for (ch, &v) in c.iter().enumerate() {
            g.sh[i * k * 3 + ch] = (v as f32 / 255.0 - 0.5) / SH_C0;
        }
    }
    let groups = ["means", "log_scales", "quats", "opacity", "sh", "features"];
    let start = match resume {
        None => 1,
        Some(ck) => {
            if ck.channels != channels || ck.sh_degree != deg {
                return Err(format!(
                    "checkpoint has {} identity channels and SH degree {}; this configuration needs {channels} and {deg}",
                    ck.channels, ck.sh_degree
                ));
            }
            let nn = ck.gaussians;
            let v3 = |a: &[f32]| {
                a.chunks_exact(3)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect::<Vec<_>>()
            };
            g.means = v3(ck.array("means")?);
            g.log_scales = v3(ck.array("log_scales")?);
            g.quats = ck
                .array("quats")?
                .chunks_exact(4)
                .map(|c| [c[0], c[1], c[2], c[3]])
                .collect();
            g.opacity_logits = ck.array("opacity")?.to_vec();
            g.sh = ck.array("sh")?.to_vec();
            g.features = ck.array("features")?.to_vec();
            if g.means.len() != nn {
                return Err(format!(
                    "checkpoint holds {} means for {nn} Gaussians",
                    g.means.len()
                ));
            }
            g.validate().map_err(|x| format!("checkpoint: {x}"))?;
            ck.iteration + 1
        }
    };
    let n = g.len();

    // Device state.
    let precision = Precision::for_device(ctx);
    let buffers = GaussianBuffers::upload_with(ctx, &g, precision).map_err(e)?;
    let master = match precision {
        Precision::F32 => None,
        Precision::F16 => Some(
            ctx.buffer_from(
                "fit.features_f32",
                if g.features.is_empty() {
                    &[0.0f32][..]
                } else {
                    &g.features
                },
            )
            .map_err(e)?,
        ),
    };
    let feat_params = master.as_ref().unwrap_or(&buffers.features);
    let targets: Vec<Buffer> = scene
        .images
        .iter()
        .map(|img| {
            let f: Vec<f32> = img.iter().map(|&b| b as f32 / 255.0).collect();
            ctx.buffer_from("fit.target", &f)
        })
        .collect::<Result<_, _>>()
        .map_err(e)?;
    let k_masks = k_inst.max(1);
    let mask_bufs: Vec<Buffer> = instances
        .iter()
        .map(|inst| {
            let mut m = vec![0f32; k_masks * px];
            for (p, &id) in inst.iter().enumerate() {
                if id >= 1 && (id as usize) <= k_inst {
                    m[(id as usize - 1) * px + p] = 1.0;
                }
            }
            ctx.buffer_from("fit.masks", &m)
        })
        .collect::<Result<_, _>>()
        .map_err(e)?;
    let code_list: Vec<u32> = if k_inst == 0 {
        vec![0]
    } else {
        scene.instance_classes.clone()
    };
    let codes_buf = ctx.buffer_from("fit.codes", &code_list).map_err(e)?;
    let cb_buf = ctx
        .buffer_from("fit.codebook", &render_codebook)
        .map_err(e)?;
    let mut dev = Device {
        raster: Rasterizer::new(ctx, n as u32, (n as u32).saturating_mul(8).max(1 << 16))
            .map_err(e)?,
        out: FrameBuffers::new(ctx, w, h, channels as u32, precision).map_err(e)?,
        g2: GradBuffers::new(ctx, n as u32, channels as u32).map_err(e)?,
        g3: ParamGrads::new(ctx, n as u32, deg).map_err(e)?,
        photo: PhotometricLoss::new(ctx, w, h).map_err(e)?,
        feat: FeatureLoss::new(ctx, px as u32, channels as u32).map_err(e)?,
        d_rgb: ctx
            .buffer("fit.d_rgb", px as u64 * 12, MemoryLocation::Device)
            .map_err(e)?,
        d_feat: ctx
            .buffer(
                "fit.d_features",
                (px * channels).max(1) as u64 * 4,
                MemoryLocation::Device,
            )
            .map_err(e)?,
    };
    let counts = [3 * n, 3 * n, 4 * n, n, 3 * k * n, channels * n];
    let states: Vec<AdamState> = groups
        .iter()
        .zip(counts)
        .map(|(name, c)| AdamState::new(ctx, name, c as u32))
        .collect::<Result<_, _>>()
        .map_err(e)?;
    if let Some(ck) = resume {
        for (st, name) in states.iter().zip(groups) {
            let (m, v) = (
                ck.array(&format!("m.{name}"))?,
                ck.array(&format!("v.{name}"))?,
            );
            if m.len() != st.count as usize || v.len() != st.count as usize {
                return Err(format!(
                    "checkpoint moments of `{name}` have the wrong size"
                ));
            }
            if !m.is_empty() {
                ctx.upload(&st.m, 0, bytemuck::cast_slice(m)).map_err(e)?;
                ctx.upload(&st.v, 0, bytemuck::cast_slice(v)).map_err(e)?;
            }
        }
    }
    let hyper = AdamHyper::new(ctx, 7).map_err(e)?;
    let flags = ctx.buffer_from("fit.flags", &[0u32; 6]).map_err(e)?;

    // Adam program (the same for every view; rebuilt when the lists grow, for the
    // visibility that selective Adam reads).
    let build_adam = |dev: &Device| -> Result<Program, String> {
        let mut rec = Recording::new();
        let params = [
            &buffers.means,
            &buffers.log_scales,
            &buffers.quats,
            &buffers.opacity_logits,
            &buffers.sh,
            feat_params,
        ];
        let grads = [
            &dev.g3.means,
            &dev.g3.log_scales,
            &dev.g3.quats,
            &dev.g3.opacity_logits,
            &dev.g3.sh,
            &dev.g2.features,
        ];
        let hyper_index = [0u32, 1, 2, 3, 4, 6];
        let strides = [3u32, 3, 4, 1, 3 * k as u32, channels.max(1) as u32];
        for i in 0..6 {
            let step = AdamStep {
                params: params[i],
                grads: grads[i],
                state: &states[i],
                hyper: &hyper,
                group: hyper_index[i],
                selective: cfg
                    .selective_adam
                    .then_some((dev.raster.radius(), strides[i])),
                flags: (&flags, i as u32),
                f16_copy: if i == 5 && master.is_some() {
                    Some(&buffers.features)
                } else {
                    None
                },
                split: if i == 4 {
                    Some((3 * k as u32, 3))
                } else {
                    None
                },
                label: groups[i],
            };
            record_adam(&mut rec, &step, &cfg.adam).map_err(e)?;
        }
        ctx.build(&rec).map_err(e)
    };
    let mut adam_prog = build_adam(&dev)?;

    let build_view = |dev: &Device, v: usize, sh: u32| -> Result<(Program, ReadBack), String> {
        let mut rec = Recording::new();
        let cam = &scene.cameras[v];
        dev.raster
            .record_forward(&mut rec, &buffers, cam, sh, [0.0; 3], &dev.out)
            .map_err(e)?;
        dev.photo
            .record(&mut rec, &dev.out.rgb, &targets[v], &dev.d_rgb, cfg.loss)
            .map_err(e)?;
        dev.feat
            .record(
                &mut rec,
                &dev.out.features,
                precision == Precision::F16,
                &mask_bufs[v],
                &codes_buf,
                code_list.len() as u32,
                &cb_buf,
                &dev.d_feat,
                cfg.lambda_feature as f32,
            )
            .map_err(e)?;
        dev.g2.record_zero(&mut rec);
        dev.raster
            .record_backward(
                &mut rec,
                &buffers,
                cam,
                [0.0; 3],
                &dev.out,
                &dev.d_rgb,
                &dev.d_feat,
                &dev.g2,
                false,
            )
            .map_err(e)?;
        dev.raster
            .record_project_backward(&mut rec, &buffers, cam, sh, &dev.g2, &dev.g3)
            .map_err(e)?;
        let rb = rec.read_back(&dev.raster.totals().all());
        Ok((ctx.build(&rec).map_err(e)?, rb))
    };

    let mut sh = 0u32;
    let mut programs: Vec<Option<(Program, ReadBack)>> = (0..views).map(|_| None).collect();
    let mut order: Vec<usize> = vec![];
    let mut last_loss = f64::NAN;
    let feat_params_ref = feat_params;
    let save = |it: u32| -> Result<(), String> {
        let dl = |b: &Buffer, len: usize| -> Result<Vec<f32>, String> {
            ctx.download_vec(b, len).map_err(e)
        };
        let params = [
            &buffers.means,
            &buffers.log_scales,
            &buffers.quats,
            &buffers.opacity_logits,
            &buffers.sh,
            feat_params_ref,
        ];
        let mut ck = Checkpoint {
            iteration: it,
            gaussians: n,
            channels,
            sh_degree: deg,
            arrays: vec![],
        };
        for ((name, p), c) in groups.iter().zip(params).zip(counts) {
            ck.arrays.push((name.to_string(), dl(p, c)?));
        }
        for (st, name) in states.iter().zip(groups) {
            ck.arrays
                .push((format!("m.{name}"), dl(&st.m, st.count as usize)?));
            ck.arrays
                .push((format!("v.{name}"), dl(&st.v, st.count as usize)?));
        }
        ck.write(&out.join(CHECKPOINT_FILE))
    };
    std::fs::create_dir_all(out).map_err(|x| format!("{}: {x}", out.display()))?;
    let mut last_it = start.saturating_sub(1);
    for it in start..=cfg.iterations {
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
        let want_sh = (it / cfg.sh_degree_interval.max(1)).min(deg);
        if want_sh != sh {
            sh = want_sh;
            programs.iter_mut().for_each(|p| *p = None);
        }
        if order.is_empty() {
            order = (0..views).collect();
            order.shuffle(&mut rng);
        }
        let v = order.pop().expect("refilled above");
        // Learning rates: position decays log-linearly over the run, scaled by the extent.
        let s = (it - 1) as f64 / cfg.iterations.max(1) as f64;
        let lr_pos = (cfg.lr_position_init.ln() * (1.0 - s) + cfg.lr_position_final.ln() * s).exp()
            * extent as f64;
        let lrs = [
            lr_pos,
            cfg.lr_scaling,
            cfg.lr_rotation,
            cfg.lr_opacity,
            cfg.lr_sh_dc,
            cfg.lr_sh_rest,
            cfg.lr_feature,
        ]
        .map(|x| x as f32);
        for (i, lr) in lrs.iter().enumerate() {
            hyper.set(i as u32, *lr, it, &cfg.adam).map_err(e)?;
        }
        loop {
            if programs[v].is_none() {
                programs[v] = Some(build_view(&dev, v, sh)?);
            }
            let (prog, rb) = programs[v].as_ref().expect("built above");
            ctx.run(prog).map_err(e)?;
            let t: Vec<u32> = prog.read_vec(*rb).map_err(e)?;
            if t[1] == 0 {
                break;
            }
            // The lists overflowed: grow them (all views' programs are rebuilt) and redo.
            let want = (t[0] as u64 * 5 / 4).min(ctx.info().max_storage_buffer_range / 4) as u32;
            programs.iter_mut().for_each(|p| *p = None);
            dev.raster = Rasterizer::new(ctx, n as u32, want.max(dev.raster.isect_capacity() * 2))
                .map_err(e)?;
            adam_prog = build_adam(&dev)?;
        }
        ctx.run(&adam_prog).map_err(e)?;
        let f: Vec<u32> = ctx.download_vec(&flags, 6).map_err(e)?;
        if let Some(bad) = f.iter().position(|&x| x != 0) {
            return Err(format!(
                "iteration {it}: the Adam update of `{}` produced NaN or Inf; stopping",
                groups[bad]
            ));
        }
        last_it = it;
        if cfg.checkpoint_interval > 0 && it % cfg.checkpoint_interval == 0 {
            save(it)?;
        }
        if it % 50 == 0 || it == cfg.iterations {
            let pl = dev.photo.read(ctx, cfg.loss).map_err(e)?;
            let fl = dev.feat.read(ctx, cfg.lambda_feature as f32).map_err(e)?;
            last_loss = pl.loss + fl;
            if !last_loss.is_finite() {
                return Err(format!("iteration {it}: the loss is {last_loss}; stopping"));
            }
            let rgb: Vec<f32> = ctx.download_vec(&dev.out.rgb, px * 3).map_err(e)?;
            let rgb8: Vec<u8> = rgb
                .iter()
                .map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect();
            let view_psnr = psnr(&rgb8, &scene.images[v]).map_err(|x| x.to_string())?;
            progress(IterStats {
                iteration: it,
                loss: last_loss,
                psnr: view_psnr,
            });
        }
    }
    save(last_it)?;
    if stop.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(format!(
            "interrupted after iteration {last_it}; the checkpoint in {} continues it (--resume)",
            out.display()
        ));
    }
    let train_s = t0.elapsed().as_secs_f64();
    drop(programs);

    // Evaluation on the training views, and the outputs.
    std::fs::create_dir_all(out.join("renders")).map_err(|x| format!("{}: {x}", out.display()))?;
    let ids = ctx
        .buffer("fit.ids", px as u64 * 4, MemoryLocation::Device)
        .map_err(e)?;
    let (mut psnr_sum, mut ssim_sum) = (0.0, 0.0);
    let mut lm = vec![];
    for (v, cam) in scene.cameras.iter().enumerate() {
        dev.raster
            .render_into(&buffers, cam, sh, [0.0; 3], &dev.out)
            .map_err(e)?;
        if !rgb_only {
            let mut rec = Recording::new();
            record_render_ids(&mut rec, &dev.out, &cb_buf, codes as u32, &ids).map_err(e)?;
            let prog = ctx.build(&rec).map_err(e)?;
            ctx.run(&prog).map_err(e)?;
        }
        let rgb: Vec<f32> = ctx.download_vec(&dev.out.rgb, px * 3).map_err(e)?;
        let rgb8: Vec<u8> = rgb
            .iter()
            .map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        psnr_sum += psnr(&rgb8, &scene.images[v]).map_err(|x| x.to_string())?;
        ssim_sum +=
            ssim(&rgb8, &scene.images[v], w as usize, h as usize, 3).map_err(|x| x.to_string())?;
        let png = |name: String, data: &[u8]| {
            sago_datasets::image_io::write_png(&out.join("renders").join(name), w, h, 3, data)
                .map_err(|x| x.to_string())
        };
        png(format!("rgb_{v:04}.png"), &rgb8)?;
        if rgb_only {
            continue;
        }
        let id: Vec<u32> = ctx.download_vec(&ids, px).map_err(e)?;
        let pred: Vec<u32> = id
            .iter()
            .map(|&c| if c == BACKGROUND_ID { 0 } else { c + 1 })
            .collect();
        lm.push(
            label_metrics(&instances[v], &pred, &LabelOptions::default())
                .map_err(|x| x.to_string())?,
        );
        let idc: Vec<u8> = id.iter().flat_map(|&c| crate::palette(c)).collect();
        png(format!("id_{v:04}.png"), &idc)?;
    }
    let mean_opt = |f: &dyn Fn(&sago_engine::metrics::LabelMetrics) -> Option<f64>| {
        let vals: Vec<f64> = lm.iter().filter_map(f).collect();
        (!vals.is_empty()).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
    };
    let summary = FitSummary {
        iterations: cfg.iterations,
        num_gaussians: n,
        seconds: t0.elapsed().as_secs_f64(),
        iters_per_s: (cfg.iterations + 1).saturating_sub(start) as f64 / train_s.max(1e-9),
        psnr: psnr_sum / views as f64,
        ssim: ssim_sum / views as f64,
        fg_ari: mean_opt(&|m| m.fg_ari),
        ari_a: mean_opt(&|m| Some(m.ari_a)),
        fg_ami: mean_opt(&|m| m.fg_ami),
        ami_a: mean_opt(&|m| Some(m.ami_a)),
        miou: mean_opt(&|m| m.miou),
        final_loss: last_loss,
    };

    // The point cloud, with the D-dimensional identity features.
    let dl = |b: &Buffer, len: usize| -> Result<Vec<f32>, String> {
        ctx.download_vec(b, len).map_err(e)
    };
    let mut outg = g.clone();
    let means = dl(&buffers.means, 3 * n)?;
    let scales = dl(&buffers.log_scales, 3 * n)?;
    let quats = dl(&buffers.quats, 4 * n)?;
    outg.means = means.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    outg.log_scales = scales.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    outg.quats = quats
        .chunks_exact(4)
        .map(|c| [c[0], c[1], c[2], c[3]])
        .collect();
    outg.opacity_logits = dl(&buffers.opacity_logits, n)?;
    outg.sh = dl(&buffers.sh, 3 * k * n)?;
    let feats = dl(feat_params, channels * n)?;
    outg.channels = if rgb_only { 0 } else { d_full };
    outg.features = match cfg.identity {
        _ if rgb_only => vec![],
        Identity::Full => feats,
        Identity::Span => {
            let mut f = vec![0f32; n * d_full];
            for i in 0..n {
                for (j, b) in basis.iter().enumerate() {
                    let a = feats[i * channels + j] as f64;
                    for kk in 0..d_full {
                        f[i * d_full + kk] += (a * b[kk]) as f32;
                    }
                }
            }
            f
        }
    };
    crate::ply::write_ply(&out.join("point_cloud.ply"), &outg).map_err(|x| x.to_string())?;
    if !rgb_only {
        crate::npy::write_f32(&out.join("codebook.npy"), &[codes, d_full], &codebook)
            .map_err(|x| x.to_string())?;
    }
    drop((
        dev, adam_prog, ids, targets, mask_bufs, codes_buf, cb_buf, states, hyper, flags, master,
        buffers,
    ));
    Ok(summary)
}
