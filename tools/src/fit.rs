//! Per-scene optimisation on the device: Gaussians with identity features fitted to one
//! scene's views with the photometric loss and the identity feature loss against a
//! codebook target (SPEC §1), Adam per parameter group (SPEC §4 learning rates), all on
//! the device. Each iteration is two recorded programs, reused across iterations: the
//! forward + losses + backward of one view (its 8-byte read-back tells whether the
//! intersection lists overflowed, in which case they grow and the view is redone), then
//! the Adam updates (their NaN flags stop the fit naming the group).
//!
//! Every `densify_interval` iterations the Gaussians are cloned, split and pruned on the
//! device and every array is compacted (`sago_engine::densify`).
//!
//! Every `reg3d_interval` iterations the 3D regulariser (kd-tree neighbours on the host,
//! loss and gradient on the device, `sago_engine::reg3d`) adds to the feature gradients.
//!
//! Identity targets come from GT masks with a fixed random codebook (`oracle`, for testing
//! the engine) or from the scene's GOLD supervision section (`gold`: soft masks, the code
//! argmax γ_k of each, and GOLD's codebook).

use std::path::Path;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use sago_engine::densify::DensifyParams;
use sago_engine::fitter::{Fitter, FitterSetup, ViewInputs};
use sago_engine::loss::LossWeights;
use sago_engine::metrics::{label_metrics, psnr, ssim, LabelOptions};
use sago_engine::optim::AdamConfig;
use sago_engine::raster::{Camera, GaussiansHost, BACKGROUND_ID};
use sago_engine::{Context, MemoryLocation};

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
    /// The scene's supervision section (GOLD masks, identity logits and codebook).
    Gold,
}

impl Supervision {
    /// The name `--supervision` and the configuration files use.
    pub fn name(self) -> &'static str {
        match self {
            Supervision::Oracle => "oracle",
            Supervision::None => "none",
            Supervision::Gold => "gold",
        }
    }

    /// The supervision of a `--supervision` name.
    pub fn parse(name: &str) -> Result<Self, String> {
        match name {
            "oracle" => Ok(Supervision::Oracle),
            "none" => Ok(Supervision::None),
            "gold" => Ok(Supervision::Gold),
            other => Err(format!(
                "--supervision must be `gold`, `oracle` or `none`, got `{other}`"
            )),
        }
    }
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
    /// λ_feature (default 0.002, where SPEC's is 1). The feature loss is a squared error over
    /// D channels of codebook rows of squared norm ≈ 40, so at 1 it outweighs the colour loss
    /// (≈ 0.03) about a thousandfold in the gradients of the geometry the two share, and the
    /// fit draws the identity maps instead of the views: on a 4-object 128 px scene, 600
    /// iterations, oracle labels, PSNR 21.5 dB at 1, 25.3 at 0.1, 28.7 at 0.01, 28.9 with no
    /// feature loss, FG-ARI 0.995 / 0.996 / 0.994. GOLD labels disagree between views where
    /// the oracle's do not (a slot takes table around its object), and there the loss costs
    /// more: on the demo scene (5 objects, bundled labels, the demo's 600 iterations) PSNR /
    /// FG-ARI 26.41 / 0.910 at 0.01, 27.13 / 0.945 at 0.005, 27.34 / 0.954 at 0.002, 27.36 /
    /// 0.956 at 0.001. The features' own Adam steps do not depend on λ (only this loss and
    /// the 3D term, scaled with it, reach them).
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
    /// The identity channels' own rate. Adam scales each parameter's steps by its own
    /// gradients, so `lambda_feature` does not speed the features (only the identity loss
    /// reaches them) and only sets how hard identity pulls on the geometry; this does. The
    /// identity maps give a pixel the background where its feature is nearer 0 than every
    /// code, so features short of half their code's length read as background. Demo scene,
    /// GOLD labels with the pixel background rule, 600 iterations (PSNR / FG-ARI / ARI-A /
    /// mIoU): 2.5e-3 (the 3DGS-style rate before) 27.34 / 0.551 / 0.620 / 0.525, 5e-3 27.33 /
    /// 0.900 / 0.813 / 0.665, **1e-2 27.31 / 0.897 / 0.805 / 0.705**, 1.5e-2 27.34 / 0.869 /
    /// 0.794 / 0.695, 3e-2 27.31 / 0.851 / 0.785 / 0.670; oracle labels 2.5e-3 27.39 / 0.972
    /// / 0.966 / 0.936, 1e-2 27.48 / 0.983 / 0.972 / 0.943.
    pub lr_feature: f64,
    /// The identity channels' rate at the end of the run: it goes from `lr_feature` to
    /// this log-linearly, as the positions' does, so that a short fit's features still
    /// reach their codes (the background is the nearer of them and 0) and a long one's
    /// settle. 0: constant at `lr_feature`.
    pub lr_feature_final: f64,
    /// Start each Gaussian's identity at the mean of the labels' targets over the pixels it
    /// projects to ([`identity_from_views`]), as its colour starts at theirs.
    pub identity_init: bool,
    /// Every how many iterations the identity is fitted (its loss, its backward, its
    /// update, the 3D regulariser; the iterations divisible by it); the others fit colour
    /// alone at a colour-only step's cost, the features and their Adam moments untouched. 0
    /// or 1: every iteration. The labels come from a 16×16 grid, so fewer identity steps
    /// serve. `sago-bench fit --scaling`, 128 px, 30 000 Gaussians, per iteration against
    /// colour only (lavapipe, 2 cores): 1: span 1.53×, full (D = 122) 5.57×; 2: 1.30×, 3.50×;
    /// **3: 1.19×, 2.66×** (the issue's bounds 1.3× and 3×). The demo scene, 600
    /// iterations, oracle labels (PSNR / FG-ARI / ARI-A / mIoU, seconds): 1 27.60 / 0.984 /
    /// 0.974 / 0.943, 50.5 s; 3 27.44 / 0.982 / 0.967 / 0.934, 37.6 s; at equal time, 3 with
    /// 800 iterations 29.11 / 0.983 / 0.974 / 0.945, 55.5 s. GOLD labels: 1 27.30 / 0.893 /
    /// 0.838 / 0.749; 3 27.33 / 0.910 / 0.832 / 0.737 in 41 s.
    pub identity_interval: u32,
    /// Learning-rate factor of the span coefficients (identity = span); 0: √(D / C), so
    /// that an Adam step moves F = Eᵀa as far as it moves the D features of `full`.
    pub span_lr_scale: f64,
    pub sh_degree_max: u32,
    pub sh_degree_interval: u32,
    /// Random initial Gaussians of a scene without points (0: from the views' resolution,
    /// [`auto_init_points`]).
    pub random_init_points: usize,
    /// Start from the scene's points when it has them (false: a random start, as for a
    /// scene without points).
    pub init_points: bool,
    /// The largest 3σ radius (px) an initial Gaussian may have in any view that sees its
    /// centre; larger initial scales are cut down to it.
    pub init_max_radius: f64,
    /// Skip the Adam update of Gaussians not visible in the iteration's view.
    pub selective_adam: bool,
    /// Iterations between checkpoints (0: only at the end and on interruption).
    pub checkpoint_interval: u32,
    pub init_opacity: f64,
    pub feature_init_std: f64,
    /// Densify (clone / split / prune) every `densify_interval` iterations after
    /// `densify_from` and before `densify_until` (0: never).
    pub densify_interval: u32,
    pub densify_from: u32,
    pub densify_until: u32,
    /// Mean view-space (NDC) position-gradient norm that triggers clone or split.
    pub densify_grad_threshold: f64,
    /// Clone when the largest scale is at most this × extent, else split.
    pub percent_dense: f64,
    /// Prune Gaussians whose opacity falls below this.
    pub prune_opacity: f64,
    /// After this iteration also prune by screen radius and world size.
    pub prune_size_after: u32,
    pub prune_screen_radius: u32,
    /// Prune when the largest scale exceeds this × extent (with the size tests).
    pub prune_world_scale: f64,
    /// Every this many iterations (before `densify_until`), σ(o) ← min(σ(o), 0.01); 0: never.
    pub opacity_reset_interval: u32,
    /// Stop growing beyond this many Gaussians (0: no limit); pruning goes on.
    pub max_gaussians: usize,
    /// GOLD supervision: each pixel's target is the code of its most probable mask alone
    /// (false: the masks' blend of codes, SPEC §1.2's F* = Σ_k M_k f*_k).
    pub gold_hard_masks: bool,
    /// GOLD supervision: at these fractions of the run, every view's masks take the code
    /// the fit renders most over their pixels ([`consensus_codes`]): the labels' codes of
    /// an object disagree between views, and the fit, seeing it from all of them, votes.
    /// Empty: the labels' codes throughout. Default: four rounds, at 1/3, 1/2, 2/3 and 5/6
    /// (the demo's 600 iterations with the bundled model's labels: FG-ARI 0.487 against
    /// 0.267 without on a 5-object scene, 0.501 against 0.189 on a 4-object one; eight
    /// rounds from 0.2 gave 0.318 on the first: early rounds fix codes the fit has not yet
    /// made consistent).
    pub gold_consensus: Vec<f64>,
    /// λ_3D of the 3D identity regulariser (SPEC §1.3; 0: off). Default 0.004: SPEC's ratio
    /// λ_3D / λ_feature = 2 (Gaussian Grouping's), at the default λ_feature.
    pub lambda_3d: f64,
    /// Iterations between regularised iterations.
    pub reg3d_interval: u32,
    /// m, the Gaussians sampled per regularised iteration.
    pub reg3d_samples: usize,
    /// k, the neighbours of each sample (at most 10).
    pub reg3d_k: usize,
    /// The kd-tree is built over at most this many Gaussians (a random subset beyond).
    pub reg3d_max_points: usize,
}

impl FitConfig {
    /// Reads a TOML configuration (any subset of the fields; the rest keep their defaults).
    pub fn from_toml_file(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Applies `KEY=VALUE` overrides (TOML values; dotted keys reach nested tables, e.g.
    /// `adam.beta1=0.95`), checked like the file: unknown keys and wrong types are refused.
    pub fn with_overrides(&self, sets: &[String]) -> Result<Self, String> {
        if sets.is_empty() {
            return Ok(self.clone());
        }
        let mut root: toml::Table =
            toml::from_str(&self.to_toml()).map_err(|e| format!("configuration: {e}"))?;
        for s in sets {
            let (key, value) = s
                .split_once('=')
                .ok_or_else(|| format!("--set {s}: expected KEY=VALUE"))?;
            let (key, value) = (key.trim(), value.trim());
            // A bare word that is not a TOML value is taken as a string (e.g. identity=span).
            let v: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.to_string()));
            let mut table = &mut root;
            let parts: Vec<&str> = key.split('.').collect();
            for part in &parts[..parts.len() - 1] {
                table = table
                    .get_mut(*part)
                    .and_then(|t| t.as_table_mut())
                    .ok_or_else(|| format!("--set {s}: `{part}` is not a table of settings"))?;
            }
            let last = parts[parts.len() - 1];
            if !table.contains_key(last) {
                return Err(format!("--set {s}: unknown setting `{key}`"));
            }
            table.insert(last.to_string(), v);
        }
        toml::from_str(&toml::to_string(&root).map_err(|e| e.to_string())?)
            .map_err(|e| format!("--set: {e}"))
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
            lambda_feature: 0.002,
            loss: LossWeights::default(),
            adam: AdamConfig::default(),
            lr_position_init: 1.6e-4,
            lr_position_final: 1.6e-6,
            lr_sh_dc: 2.5e-3,
            lr_sh_rest: 1.25e-4,
            lr_opacity: 0.025,
            lr_scaling: 0.005,
            lr_rotation: 0.001,
            lr_feature: 1e-2,
            lr_feature_final: 0.0,
            identity_init: true,
            identity_interval: 3,
            span_lr_scale: 0.0,
            sh_degree_max: 3,
            sh_degree_interval: 1000,
            random_init_points: 0,
            init_points: true,
            init_max_radius: 8.0,
            selective_adam: false,
            checkpoint_interval: 1000,
            init_opacity: 0.1,
            feature_init_std: 0.1,
            densify_interval: 100,
            densify_from: 500,
            densify_until: 15_000,
            densify_grad_threshold: 2e-4,
            percent_dense: 0.01,
            prune_opacity: 0.005,
            prune_size_after: 3000,
            prune_screen_radius: 20,
            prune_world_scale: 0.1,
            opacity_reset_interval: 3000,
            max_gaussians: 0,
            gold_hard_masks: true,
            gold_consensus: vec![0.33, 0.5, 0.67, 0.83],
            lambda_3d: 0.004,
            reg3d_interval: 5,
            reg3d_samples: 1000,
            reg3d_k: 5,
            reg3d_max_points: 200_000,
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
    /// Gaussians at the start (after initialisation or the checkpoint).
    pub initial_gaussians: usize,
    pub densifications: u32,
    /// GOLD consensus rounds ([`FitConfig::gold_consensus`]): (iteration, masks whose code
    /// changed, the share of labelled pixels rendered with their mask's code before; a
    /// round under [`CONSENSUS_MIN_AGREEMENT`] changes none).
    pub consensus: Vec<(u32, usize, f64)>,
    pub fg_ari: Option<f64>,
    pub ari_a: Option<f64>,
    pub fg_ami: Option<f64>,
    pub ami_a: Option<f64>,
    pub miou: Option<f64>,
    pub final_loss: f64,
    /// The parts written under [`OBJECTS_DIR`]: code (None: the background) and Gaussians.
    pub objects: Vec<(Option<u32>, usize)>,
    /// Device time per kernel of the training iterations alone (the final evaluation renders
    /// left out).
    #[serde(skip)]
    pub train_perf: sago_engine::PerfCounters,
}

impl FitSummary {
    /// The `run.json` record of a finished fit, the fields shared by `sago-fit` and the
    /// batch (each adds its own).
    pub fn run_record(
        &self,
        name: &str,
        scene_file: &Path,
        cfg: &FitConfig,
        scene: &FitScene,
        device: &str,
    ) -> serde_json::Value {
        serde_json::json!({
            "scene": name,
            "scene_file": std::fs::canonicalize(scene_file)
                .unwrap_or(scene_file.to_path_buf())
                .display()
                .to_string(),
            "supervision": cfg.supervision,
            "identity": cfg.identity,
            "iterations": self.iterations,
            "num_gaussians": self.num_gaussians,
            "initial_gaussians": self.initial_gaussians,
            "densifications": self.densifications,
            "consensus_changed": self.consensus,
            "views": scene.cameras.len(),
            "seconds": self.seconds,
            "iters_per_s": self.iters_per_s,
            "psnr": self.psnr,
            "ssim": self.ssim,
            "fg_ari": self.fg_ari,
            "ari_a": self.ari_a,
            "fg_ami": self.fg_ami,
            "ami_a": self.ami_a,
            "miou": self.miou,
            "final_loss": self.final_loss,
            "objects": self.objects.iter().map(|&(c, n)| serde_json::json!({
                "code": c,
                "gaussians": n,
                "file": format!("{OBJECTS_DIR}/{}", object_file(c)),
            })).collect::<Vec<_>>(),
            "instance_classes": scene.instance_classes_json(),
            "device": device,
        })
    }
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
    /// The scene's GOLD supervision, when it has a section.
    pub gold: Option<GoldTargets>,
}

impl FitScene {
    /// `run.json`'s `instance_classes`: instance value (as a string) → class, for the
    /// instances of known class (`u32::MAX` marks an unknown one).
    pub fn instance_classes_json(&self) -> serde_json::Map<String, serde_json::Value> {
        self.instance_classes
            .iter()
            .enumerate()
            .filter(|(_, &c)| c != u32::MAX)
            .map(|(i, &c)| ((i + 1).to_string(), c.into()))
            .collect()
    }
}

/// GOLD supervision of a scene, as the feature loss takes it: per view, K soft masks and
/// the code c*_k = argmax_c γ_kc of each; the codebook e_glo.
pub struct GoldTargets {
    pub producer: String,
    pub k: usize,
    pub codes: usize,
    pub dim: usize,
    /// Per view [K][H·W] mask values in [0, 1].
    pub masks: Vec<Vec<f32>>,
    /// Per view [K] code of each mask.
    pub mask_codes: Vec<Vec<u32>>,
    /// [C][D]
    pub codebook: Vec<f32>,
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
            gold: s.supervision().map(|sup| {
                let (k, c) = (sup.k as usize, sup.c as usize);
                let px = (w * h) as usize;
                GoldTargets {
                    producer: sup.producer.to_string(),
                    k,
                    codes: c,
                    dim: sup.d as usize,
                    masks: (0..s.num_views())
                        .map(|v| {
                            sup.masks[v * k * px..(v + 1) * k * px]
                                .iter()
                                .map(|&m| m as f32 / 255.0)
                                .collect()
                        })
                        .collect(),
                    mask_codes: (0..s.num_views())
                        .map(|v| {
                            (0..k)
                                .map(|j| {
                                    let l = &sup.logits[(v * k + j) * c..(v * k + j + 1) * c];
                                    crate::gold::argmax(l) as u32
                                })
                                .collect()
                        })
                        .collect(),
                    codebook: sup.codebook.to_vec(),
                }
            }),
        })
    }
}

/// Initial Gaussians of a scene without points when `random_init_points` is 0: half the
/// pixels of its largest view, within [`MIN_AUTO_INIT`, `MAX_AUTO_INIT`]. A random cloud
/// is only a start (densification grows it where the views need detail), and beyond a few
/// Gaussians per pixel every pixel walks long lists of Gaussians that are about to be pruned:
/// the old fixed default, 100 000, made a 64×64 capture take 41 s per iteration.
pub fn auto_init_points(cams: &[Camera]) -> usize {
    let px = cams
        .iter()
        .map(|c| c.width as usize * c.height as usize)
        .max()
        .unwrap_or(0);
    (px / 2).clamp(MIN_AUTO_INIT, MAX_AUTO_INIT)
}

pub const MIN_AUTO_INIT: usize = 1_000;
pub const MAX_AUTO_INIT: usize = 100_000;

/// Where `p` projects into `cam`'s image, in front of its near plane: pixel coordinates and
/// depth.
fn project_to_view(cam: &Camera, p: [f32; 3]) -> Option<(f32, f32, f32)> {
    let v = &cam.viewmat;
    let q: [f32; 3] =
        std::array::from_fn(|r| v[r][0] * p[0] + v[r][1] * p[1] + v[r][2] * p[2] + v[r][3]);
    if q[2] <= cam.near.max(1e-6) {
        return None;
    }
    let (u, w) = (cam.fx * q[0] / q[2] + cam.cx, cam.fy * q[1] / q[2] + cam.cy);
    (u >= 0.0 && u < cam.width as f32 && w >= 0.0 && w < cam.height as f32).then_some((u, w, q[2]))
}

/// Whether `p` projects into `cam`'s image in front of its near plane; its depth if so.
fn depth_in_view(cam: &Camera, p: [f32; 3]) -> Option<f32> {
    project_to_view(cam, p).map(|(_, _, z)| z)
}

/// Initial colours of a random start: each point's mean over the views that see it of the
/// pixel it projects to (RGB8 images, [H][W][3] per view), mid-grey where none does. Without
/// occlusion the mean mixes the surfaces along each ray, but it starts the colours near the
/// capture's, where random colours cost the first thousand iterations several dB.
fn colours_from_views(pts: &[[f32; 3]], cams: &[Camera], images: &[Vec<u8>]) -> Vec<[u8; 3]> {
    pts.iter()
        .map(|&p| {
            let (mut sum, mut n) = ([0u32; 3], 0u32);
            for (cam, img) in cams.iter().zip(images) {
                let Some((u, w, _)) = project_to_view(cam, p) else {
                    continue;
                };
                let i = 3 * (w as usize * cam.width as usize + u as usize);
                if let Some(px) = img.get(i..i + 3) {
                    for k in 0..3 {
                        sum[k] += px[k] as u32;
                    }
                    n += 1;
                }
            }
            if n == 0 {
                [128; 3]
            } else {
                sum.map(|s| ((s + n / 2) / n) as u8)
            }
        })
        .collect()
}

/// Each point's identity feature from the labels, as its colour comes from the pixels it
/// projects to: the mean over the views that see it of the identity target there, Σ_k
/// m_k e_{code_k} (`masks` [K][P] and `codes` per view, `codebook` [C][channels] in the
/// rendered channels). A point on one object in every view starts at its code; one that
/// falls on different objects or on the background in different views starts between
/// them, nearer 0. Without it the features start near 0 and must grow to half their code's
/// length before the identity maps show them, which a short fit does not give them.
fn identity_from_views(
    pts: &[[f32; 3]],
    cams: &[Camera],
    masks: &[&[f32]],
    codes: &[&[u32]],
    codebook: &[f32],
    channels: usize,
) -> Vec<f32> {
    let n_codes = codebook.len().checked_div(channels).unwrap_or(0);
    let mut out = vec![0f32; pts.len() * channels];
    let mut weights = vec![0f32; n_codes];
    for (i, &p) in pts.iter().enumerate() {
        weights.iter_mut().for_each(|w| *w = 0.0);
        let mut seen = 0u32;
        for ((cam, m), c) in cams.iter().zip(masks).zip(codes) {
            let Some((u, w, _)) = project_to_view(cam, p) else {
                continue;
            };
            let px = (cam.width * cam.height) as usize;
            let at = w as usize * cam.width as usize + u as usize;
            seen += 1;
            for (k, &code) in c.iter().enumerate() {
                let v = m.get(k * px + at).copied().unwrap_or(0.0);
                if v != 0.0 && (code as usize) < n_codes {
                    weights[code as usize] += v;
                }
            }
        }
        if seen == 0 {
            continue;
        }
        let f = &mut out[i * channels..(i + 1) * channels];
        for (c, &wc) in weights.iter().enumerate() {
            if wc != 0.0 {
                let e = &codebook[c * channels..(c + 1) * channels];
                for (fj, ej) in f.iter_mut().zip(e) {
                    *fj += wc / seen as f32 * ej;
                }
            }
        }
    }
    out
}

/// `n` points uniform in the cube of side `extent` around `centre`, kept only where at
/// least two views (one, for a single view) see them: points behind or beside every camera
/// never receive a gradient and only cost intersections. After 64·n draws the rest are
/// taken as drawn (a cube the cameras barely see).
fn random_points_in_views(
    cams: &[Camera],
    centre: [f32; 3],
    extent: f32,
    n: usize,
    rng: &mut impl rand::Rng,
) -> Vec<[f32; 3]> {
    let need = cams.len().min(2);
    let mut out = Vec::with_capacity(n);
    let mut draws = 0usize;
    while out.len() < n {
        let p: [f32; 3] = std::array::from_fn(|k| centre[k] + rng.gen_range(-0.5..0.5) * extent);
        draws += 1;
        let seen = cams
            .iter()
            .filter(|c| depth_in_view(c, p).is_some())
            .take(need)
            .count();
        if seen >= need || draws > 64 * n {
            out.push(p);
        }
    }
    out
}

/// Caps each initial scale (world units, `scales[i]` for `pts[i]`) so that its 3σ radius
/// spans at most `max_radius` pixels in every view that sees its centre (`init_max_radius`):
/// larger ones cross many tiles' lists, and the pixel walks of a random start are then
/// dominated by a few Gaussians near the cameras.
fn cap_initial_scales(pts: &[[f32; 3]], scales: &mut [f32], cams: &[Camera], max_radius: f32) {
    for (p, s) in pts.iter().zip(scales.iter_mut()) {
        for c in cams {
            if let Some(z) = depth_in_view(c, *p) {
                let cap = max_radius / 3.0 * z / c.fx.max(c.fy);
                *s = s.min(cap);
            }
        }
    }
}

/// Where an inward-facing capture looks: the point nearest, in least squares, to every
/// camera's optical axis (camera centre `c`, unit forward axis `d`): Σ (I − d dᵀ) x = Σ (I − d dᵀ) c.
/// Random initial points are spread around it rather than around the cameras' centroid, which
/// for a capture circling an object lies among the cameras, metres from the object (the fox:
/// 4.2 units off, outside the cube the points were drawn from). None when the axes are too close
/// to parallel for one point (a forward-facing capture: the smallest eigenvalue of the system
/// under `MIN_AXIS_SPREAD` × views) or when the point is behind a quarter of the cameras.
fn look_at_point(cams: &[([f32; 3], [f32; 3])]) -> Option<[f32; 3]> {
    /// Smallest eigenvalue of Σ (I − d dᵀ) per view: sin² of the axes' spread, about; 0.05 is
    /// a spread of about 13° (an orbit gives 0.5, a forward-facing sweep a few hundredths).
    const MIN_AXIS_SPREAD: f64 = 0.05;
    if cams.len() < 2 {
        return None;
    }
    let mut a = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    for (c, d) in cams {
        let n = (d.iter().map(|x| (*x as f64).powi(2)).sum::<f64>()).sqrt();
        if !n.is_finite() || n <= 0.0 {
            return None;
        }
        let d: [f64; 3] = std::array::from_fn(|k| d[k] as f64 / n);
        for i in 0..3 {
            for j in 0..3 {
                let p = if i == j { 1.0 } else { 0.0 } - d[i] * d[j];
                a[i][j] += p;
                b[i] += p * c[j] as f64;
            }
        }
    }
    if sym3_min_eigenvalue(&a) < MIN_AXIS_SPREAD * cams.len() as f64 {
        return None;
    }
    let x = solve3(&a, &b)?;
    let behind = cams
        .iter()
        .filter(|(c, d)| {
            (0..3)
                .map(|k| (x[k] - c[k] as f64) * d[k] as f64)
                .sum::<f64>()
                <= 0.0
        })
        .count();
    (behind * 4 < cams.len()).then(|| x.map(|v| v as f32))
}

/// Smallest eigenvalue of a symmetric 3×3 matrix (the trigonometric closed form).
fn sym3_min_eigenvalue(a: &[[f64; 3]; 3]) -> f64 {
    let p1 = a[0][1].powi(2) + a[0][2].powi(2) + a[1][2].powi(2);
    let q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
    if p1 == 0.0 {
        return a[0][0].min(a[1][1]).min(a[2][2]);
    }
    let p2 = (0..3).map(|i| (a[i][i] - q).powi(2)).sum::<f64>() + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let bm: [[f64; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| (a[i][j] - if i == j { q } else { 0.0 }) / p)
    });
    let phi = (det3(&bm) / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
    q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
}

fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// x with a x = b by Cramer's rule; None when a is singular or x not finite.
fn solve3(a: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let d = det3(a);
    if d == 0.0 || !d.is_finite() {
        return None;
    }
    let x: [f64; 3] = std::array::from_fn(|k| {
        let m: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| if j == k { b[i] } else { a[i][j] }));
        det3(&m) / d
    });
    x.iter().all(|v| v.is_finite()).then_some(x)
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

/// Neighbour lists for the 3D regulariser: `samples` Gaussians drawn from a pool of at most
/// `max_points`, each followed by its `k` nearest other pool members (kd-tree on the
/// positions, which the regulariser treats as constants). `[samples][1 + k]`.
pub fn reg3d_neighbours(
    means: &[f32],
    samples: usize,
    k: usize,
    max_points: usize,
    rng: &mut impl Rng,
) -> Result<Vec<u32>, String> {
    let n = means.len() / 3;
    let mut pool: Vec<u32> = (0..n as u32).collect();
    if n > max_points {
        pool.partial_shuffle(rng, max_points);
        pool.truncate(max_points);
    }
    if pool.len() < k + 1 || samples == 0 {
        return Ok(vec![]);
    }
    let pts: Vec<[f32; 3]> = pool
        .iter()
        .map(|&i| {
            let p = &means[3 * i as usize..3 * i as usize + 3];
            // Non-finite positions would poison the tree; they stand far away instead.
            std::array::from_fn(|c| if p[c].is_finite() { p[c] } else { 1e30 })
        })
        .collect();
    let tree = std::panic::catch_unwind(|| {
        kiddo::immutable::float::kdtree::ImmutableKdTree::<f32, u32, 3, 32>::new_from_slice(&pts)
    })
    .map_err(|_| {
        format!(
            "3D regulariser: the kd-tree over {} positions failed",
            pts.len()
        )
    })?;
    let chosen: Vec<usize> =
        rand::seq::index::sample(rng, pool.len(), samples.min(pool.len())).into_vec();
    let mut out = Vec::with_capacity(chosen.len() * (k + 1));
    for s in chosen {
        let near = tree.nearest_n::<kiddo::SquaredEuclidean>(&pts[s], k + 1);
        out.push(pool[s]);
        let mut got = 0;
        for nb in near {
            if nb.item as usize != s && got < k {
                out.push(pool[nb.item as usize]);
                got += 1;
            }
        }
        // Ties at distance zero may leave out another point rather than the sample itself.
        while got < k {
            out.push(pool[(s + 1 + got) % pool.len()]);
            got += 1;
        }
    }
    Ok(out)
}

/// Orthonormal basis (rows) of the span of the codebook's rows, by Gram–Schmidt.
pub(crate) fn span_basis(codebook: &[f32], c: usize, d: usize) -> Vec<Vec<f64>> {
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

/// Iterations a fit needs after an opacity reset for the opacities to come back (the
/// warm-up the schedule gives before its first densification, `densify_from`'s default). A
/// reset closer to the end is skipped: at the last iteration of a 3 000-iteration fit (the
/// default interval) it left every Gaussian at opacity 0.01 and the final renders at 7.6 dB
/// (37 dB one iteration before).
pub const OPACITY_RECOVERY_ITERATIONS: u32 = 500;

/// A render in [0, 1] as RGB8.
fn to_rgb8(rgb: &[f32]) -> Vec<u8> {
    rgb.iter()
        .map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect()
}

/// Fits `scene` and writes the run into `out`. `progress(iteration, loss)` is called after
/// every iteration, with the last measured loss ([`IterStats`]).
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

/// What [`fit_with_stats`] reports after every iteration.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct IterStats {
    pub iteration: u32,
    /// Photometric + identity loss of the last measured iteration's view (NaN before the
    /// first measurement).
    pub loss: f64,
    /// PSNR (dB) of the last measured iteration's render of its view (before that
    /// iteration's update).
    pub psnr: f64,
    /// Whether loss and PSNR were measured at this iteration: every 50th, the last, and
    /// any iteration [`MEASURE_EVERY_S`] after the previous measurement.
    pub measured: bool,
    /// Whether this is a point of the loss curve: every 50th iteration and the last, never
    /// one the wall clock chose, so that curves (and a resumed batch's results) do not
    /// depend on the machine's speed.
    pub on_curve: bool,
    /// Wall time of this iteration.
    pub seconds: f64,
    /// Gaussians after this iteration.
    pub gaussians: usize,
    /// Tile intersections of this iteration's view, and its pixels.
    pub intersections: u32,
    pub pixels: u32,
}

/// Longest wall time between two measured iterations, so that a slow fit still reports
/// its loss (the progress lines of a log follow this).
pub const MEASURE_EVERY_S: f64 = 10.0;

/// An iteration slower than this is reported with what makes it slow.
pub const SLOW_ITERATION_S: f64 = 60.0;

impl IterStats {
    /// A measured point of a loss curve (read back from a file).
    pub fn point(iteration: u32, loss: f64, psnr: f64) -> Self {
        IterStats {
            iteration,
            loss,
            psnr,
            measured: true,
            on_curve: true,
            seconds: 0.0,
            gaussians: 0,
            intersections: 0,
            pixels: 0,
        }
    }

    /// Why this iteration was slow, when it took over [`SLOW_ITERATION_S`].
    pub fn slow_note(&self) -> Option<String> {
        (self.seconds > SLOW_ITERATION_S).then(|| {
            format!(
                "iteration {} took {:.0} s: {} Gaussians, {} tile intersections in its view ({:.0} per pixel); \
                 fewer Gaussians (`random_init_points`, `max_gaussians`) or smaller initial scales make iterations faster",
                self.iteration,
                self.seconds,
                self.gaussians,
                self.intersections,
                self.intersections as f64 / self.pixels.max(1) as f64
            )
        })
    }
}

/// [`fit`], reporting [`IterStats`] (loss and the training view's PSNR) now and then. Three
/// parts, each alone: [`FitRun::set_up`] (targets, initial Gaussians, the fitter), the
/// loop [`FitRun::train`] over one [`Schedule`], and [`FitRun::outputs`] (evaluation and
/// files).
pub fn fit_with_stats(
    ctx: &Context,
    scene: &FitScene,
    cfg: &FitConfig,
    out: &Path,
    resume: Option<&Checkpoint>,
    stop: &std::sync::atomic::AtomicBool,
    progress: impl FnMut(IterStats),
) -> Result<FitSummary, String> {
    let t0 = Instant::now();
    let perf0 = ctx.perf();
    let mut run = FitRun::set_up(ctx, scene, cfg, resume)?;
    let schedule = Schedule::new(cfg, &run)?;
    std::fs::create_dir_all(out).map_err(|x| format!("{}: {x}", out.display()))?;
    let trained = run.train(&schedule, scene, out, resume, stop, progress)?;
    let train_s = t0.elapsed().as_secs_f64();
    let train_perf = ctx.perf().since(&perf0);
    let mut summary = run.outputs(scene, out, &trained)?;
    summary.seconds = t0.elapsed().as_secs_f64();
    summary.iters_per_s = (cfg.iterations + 1).saturating_sub(run.start) as f64 / train_s.max(1e-9);
    summary.train_perf = train_perf;
    Ok(summary)
}

/// A fit once set up: the fitter on the device with its Gaussians and views, and what the
/// loop and the outputs read of the targets.
struct FitRun<'s> {
    ctx: &'s Context,
    cfg: &'s FitConfig,
    fitter: Fitter<'s>,
    /// The view order and the regulariser's draws continue the initialisation's stream.
    rng: rand_pcg::Pcg64,
    /// No identity: colour only.
    rgb_only: bool,
    /// GOLD supervision (the consensus rounds re-code its masks).
    gold: bool,
    /// Identity channels rendered (D for `full`, the span's rank for `span`, 0 colour only).
    channels: usize,
    sh_degree: u32,
    codes: usize,
    /// The codebook [codes][d_full] and, for `span`, the orthonormal basis of its rows.
    d_full: usize,
    codebook: Vec<f32>,
    basis: Vec<Vec<f64>>,
    /// GT instance ids per view (zeros where the scene has none: no ID metrics).
    instances: std::borrow::Cow<'s, [Vec<u32>]>,
    /// The GOLD masks the target is built from and the consensus votes are counted over.
    gold_masks: std::borrow::Cow<'s, [Vec<f32>]>,
    masks_per_view: usize,
    /// Each view's mask codes as the consensus rounds leave them.
    codes_now: Vec<Vec<u32>>,
    /// The first iteration (after the checkpoint's, when resumed).
    start: u32,
    /// The cameras' spread: position learning rates and densification scales follow it.
    extent: f32,
    initial_gaussians: usize,
    lr_feature: f64,
    /// The identity map of a render, H·W u32.
    ids: sago_engine::Buffer,
    /// Pixels of a view.
    px: usize,
}

/// What the loop leaves for the outputs.
struct Trained {
    last_loss: f64,
    densifications: u32,
    consensus: Vec<(u32, usize, f64)>,
}

impl<'s> FitRun<'s> {
    /// Checks the configuration, builds the identity targets (oracle: GT masks and a fixed
    /// random codebook; gold: the supervision section) and the initial Gaussians (the
    /// scene's points, a random start, or the checkpoint's), and the fitter.
    fn set_up(
        ctx: &'s Context,
        scene: &'s FitScene,
        cfg: &'s FitConfig,
        resume: Option<&Checkpoint>,
    ) -> Result<Self, String> {
        let e = |e: sago_engine::Error| e.to_string();
        let views = scene.cameras.len();
        if views == 0 {
            return Err(format!("scene {}: no views", scene.name));
        }
        if !(cfg.span_lr_scale >= 0.0 && cfg.span_lr_scale.is_finite()) {
            return Err(format!(
                "config span_lr_scale: expected 0 (automatic) or a positive factor, got {}",
                cfg.span_lr_scale
            ));
        }
        if !(cfg.lr_feature_final >= 0.0 && cfg.lr_feature_final.is_finite())
            || (cfg.lr_feature_final > 0.0 && (cfg.lr_feature <= 0.0 || cfg.lr_feature.is_nan()))
        {
            return Err(format!(
                "config lr_feature_final: expected 0 (constant) or a positive rate with a positive lr_feature, got {} (lr_feature {})",
                cfg.lr_feature_final, cfg.lr_feature
            ));
        }
        if !(cfg.init_max_radius > 0.0 && cfg.init_max_radius.is_finite()) {
            return Err(format!(
                "config init_max_radius: expected a positive radius in pixels, got {}",
                cfg.init_max_radius
            ));
        }
        let (w, h) = (scene.width, scene.height);
        let px = (w * h) as usize;
        let rgb_only = cfg.supervision == Supervision::None;
        let gold = match cfg.supervision {
            Supervision::Gold => Some(scene.gold.as_ref().ok_or_else(|| {
                format!(
                    "scene {}: has no supervision section; write one with `sago-gold label`, \
                     or use supervision oracle",
                    scene.name
                )
            })?),
            _ => None,
        };
        let instances: std::borrow::Cow<'s, [Vec<u32>]> =
            if rgb_only || (gold.is_some() && scene.instances.is_none()) {
                // No GT masks: colour-only fits, or GOLD fits of scenes without GT (no ID
                // metrics).
                vec![vec![0; px]; views].into()
            } else {
                scene
                    .instances
                    .as_deref()
                    .ok_or_else(|| {
                        format!(
                            "scene {}: oracle supervision needs GT instance masks, and it has \
                             none (use supervision none for colour only)",
                            scene.name
                        )
                    })?
                    .into()
            };
        let k_inst = scene.instance_classes.len();
        let max_class = scene.instance_classes.iter().copied().max().unwrap_or(0) as usize;
        let (codes, d_full) = match gold {
            Some(g) => (g.codes, g.dim),
            None => (cfg.codes.max(max_class + 1), cfg.feature_dim),
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.seed);
        // The oracle codebook: fixed, random, C × D (SPEC: for testing the engine only); GOLD
        // brings its own.
        let codebook: Vec<f32> = match gold {
            Some(g) => g.codebook.clone(),
            None => {
                let mut r = rand_pcg::Pcg64::seed_from_u64(0x5a60_c0de);
                (0..codes * d_full)
                    .map(|_| r.gen_range(-1.0f32..1.0))
                    .collect()
            }
        };
        if codes == 0 || d_full == 0 || codebook.len() != codes * d_full {
            return Err(format!(
                "scene {}: codebook of {} values for {codes} codes of width {d_full}",
                scene.name,
                codebook.len()
            ));
        }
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
        // Adam moves each coordinate by about the learning rate, so r span coefficients
        // move F √(D / r) times less far per step than D full features at the same rate.
        let lr_feature = match cfg.identity {
            Identity::Span if channels > 0 && cfg.span_lr_scale > 0.0 => {
                cfg.lr_feature * cfg.span_lr_scale
            }
            Identity::Span if channels > 0 => {
                cfg.lr_feature * (d_full as f64 / channels as f64).sqrt()
            }
            _ => cfg.lr_feature,
        };
        let extent = camera_extent(&scene.cameras);
        let (g, start) = initial_gaussians(scene, cfg, channels, extent, resume, &mut rng)?;
        let sh_degree = g.sh_degree;

        // Per view: the masks the target is built from and the code of each (GOLD's
        // borrowed from the scene; the oracle's built here, one code list for every view).
        let (oracle_masks, oracle_codes): (Vec<Vec<f32>>, Vec<u32>) = match gold {
            Some(_) => (vec![], vec![]),
            None => {
                let k_masks = k_inst.max(1);
                let m = instances
                    .iter()
                    .map(|inst| {
                        let mut m = vec![0f32; k_masks * px];
                        for (p, &id) in inst.iter().enumerate() {
                            if id >= 1 && (id as usize) <= k_inst {
                                m[(id as usize - 1) * px + p] = 1.0;
                            }
                        }
                        m
                    })
                    .collect();
                let codes = if k_inst == 0 {
                    vec![0]
                } else {
                    scene.instance_classes.clone()
                };
                (m, codes)
            }
        };
        let gold_masks: std::borrow::Cow<'s, [Vec<f32>]> = match gold {
            Some(g) if cfg.gold_hard_masks => g
                .masks
                .iter()
                .map(|m| harden(m, g.k, px))
                .collect::<Vec<_>>()
                .into(),
            Some(g) => g.masks.as_slice().into(),
            None => Vec::new().into(),
        };
        let (view_masks, view_codes, masks_per_view): (&[Vec<f32>], Vec<&[u32]>, usize) = match gold
        {
            Some(g) => (
                &gold_masks,
                g.mask_codes.iter().map(Vec::as_slice).collect(),
                g.k,
            ),
            None => (
                &oracle_masks,
                vec![&oracle_codes; views],
                oracle_codes.len(),
            ),
        };
        let mut g = g;
        if channels > 0 && resume.is_none() && cfg.identity_init {
            let m: Vec<&[f32]> = view_masks.iter().map(Vec::as_slice).collect();
            let f0 = identity_from_views(
                &g.means,
                &scene.cameras,
                &m,
                &view_codes,
                &render_codebook,
                channels,
            );
            for (f, a) in g.features.iter_mut().zip(f0) {
                *f += a;
            }
        }
        let densify_on = cfg.densify_interval > 0 && cfg.densify_until > cfg.densify_from;
        let reg_on = channels > 0 && cfg.lambda_3d > 0.0 && cfg.reg3d_interval > 0;
        if reg_on && !(1..=sago_engine::reg3d::MAX_NEIGHBOURS as usize).contains(&cfg.reg3d_k) {
            return Err(format!(
                "reg3d_k is {}; the 3D regulariser takes 1 to {} neighbours",
                cfg.reg3d_k,
                sago_engine::reg3d::MAX_NEIGHBOURS
            ));
        }
        let inputs: Vec<ViewInputs> = (0..views)
            .map(|v| ViewInputs {
                camera: scene.cameras[v].clone(),
                image: &scene.images[v],
                masks: &view_masks[v],
                codes: view_codes[v],
            })
            .collect();
        let setup = FitterSetup {
            width: w,
            height: h,
            codebook: render_codebook,
            codes,
            masks_per_view,
            loss: cfg.loss,
            lambda_feature: cfg.lambda_feature as f32,
            adam: cfg.adam,
            selective_adam: cfg.selective_adam,
            lambda_3d: cfg.lambda_3d as f32,
            reg3d_k: cfg.reg3d_k,
            densify: densify_on,
        };
        let mut fitter = Fitter::new(ctx, setup, &g, &inputs).map_err(e)?;
        let codes_now: Vec<Vec<u32>> = view_codes.iter().map(|c| c.to_vec()).collect();
        drop((inputs, view_codes));
        drop(oracle_masks);
        if let Some(ck) = resume {
            fitter
                .load_state(&|name| ck.array(name).ok())
                .map_err(|x| format!("checkpoint: {x}"))?;
        }
        let ids = ctx
            .buffer("fit.ids", px as u64 * 4, MemoryLocation::Device)
            .map_err(e)?;
        Ok(FitRun {
            ctx,
            cfg,
            fitter,
            rng,
            rgb_only,
            gold: gold.is_some(),
            channels,
            sh_degree,
            codes,
            d_full,
            codebook,
            basis,
            instances,
            gold_masks,
            masks_per_view,
            codes_now,
            start,
            extent,
            initial_gaussians: g.len(),
            lr_feature,
            ids,
            px,
        })
    }

    /// The checkpoint of the fit at iteration `it`.
    fn save(&self, out: &Path, it: u32) -> Result<(), String> {
        let e = |e: sago_engine::Error| e.to_string();
        let mut ck = Checkpoint {
            iteration: it,
            gaussians: self.fitter.len(),
            channels: self.channels,
            sh_degree: self.sh_degree,
            arrays: self.fitter.param_arrays().map_err(e)?,
        };
        ck.arrays.extend(self.fitter.state_arrays().map_err(e)?);
        ck.write(&out.join(CHECKPOINT_FILE))
    }

    /// One consensus round at iteration `it`, recorded in `rounds`.
    fn vote(&mut self, it: u32, rounds: &mut Vec<(u32, usize, f64)>) -> Result<(), String> {
        let (changed, agreement) = consensus_codes(
            &mut self.fitter,
            &self.ids,
            &self.gold_masks,
            self.masks_per_view,
            self.px,
            &mut self.codes_now,
        )?;
        rounds.push((it, changed, agreement));
        Ok(())
    }

    /// The iterations from `start` to the schedule's last: per iteration one view's step,
    /// then whatever `schedule` asks of it (regulariser, update, densification, opacity
    /// reset, consensus round, checkpoint); `progress` after each. Stops with the
    /// checkpoint written when `stop` is set.
    fn train(
        &mut self,
        schedule: &Schedule,
        scene: &FitScene,
        out: &Path,
        resume: Option<&Checkpoint>,
        stop: &std::sync::atomic::AtomicBool,
        mut progress: impl FnMut(IterStats),
    ) -> Result<Trained, String> {
        let e = |e: sago_engine::Error| e.to_string();
        let cfg = self.cfg;
        let views = scene.cameras.len();
        let (w, h) = (scene.width, scene.height);
        let mut order: Vec<usize> = vec![];
        let mut trained = Trained {
            last_loss: f64::NAN,
            densifications: 0,
            consensus: vec![],
        };
        let mut last_it = self.start.saturating_sub(1);
        let mut last_saved: Option<u32> = resume.map(|c| c.iteration);
        let kept = |at: Option<u32>| match at {
            Some(i) => format!(
                "the last good checkpoint, iteration {i}, is kept in {}",
                out.join(CHECKPOINT_FILE).display()
            ),
            None => "no checkpoint was written yet".to_string(),
        };
        let mut last_measured = Instant::now();
        let mut last_psnr = f64::NAN;
        // A resumed run past a round votes once before going on (the codes are not
        // checkpointed).
        if schedule.rounds.iter().any(|&r| r < self.start) {
            self.vote(self.start - 1, &mut trained.consensus)?;
        }
        for it in self.start..=cfg.iterations {
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                break;
            }
            let it_start = Instant::now();
            self.fitter
                .set_sh_degree(schedule.sh_degree(it, self.sh_degree));
            if order.is_empty() {
                order = (0..views).collect();
                order.shuffle(&mut self.rng);
            }
            let v = order.pop().expect("refilled above");
            let identity = schedule.identity(it);
            let step = match identity {
                true => self.fitter.view_step(v),
                false => self.fitter.colour_step(v),
            }
            .map_err(|x| format!("iteration {it}: {x}"))?;
            // The 3D regulariser adds its feature gradients before the update.
            if schedule.regularise(it) {
                let means = self.fitter.means().map_err(e)?;
                let mut r = rand_pcg::Pcg64::seed_from_u64(
                    cfg.seed ^ (it as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
                );
                let idx = reg3d_neighbours(
                    &means,
                    cfg.reg3d_samples,
                    cfg.reg3d_k,
                    cfg.reg3d_max_points,
                    &mut r,
                )?;
                self.fitter.regularise(&idx).map_err(e)?;
            }
            let lrs = schedule.learning_rates(it);
            match identity {
                true => self.fitter.optimiser_step(it, lrs),
                false => self.fitter.colour_optimiser_step(it, lrs),
            }
            .map_err(|x| format!("iteration {it}: {x}; stopping ({})", kept(last_saved)))?;
            if let Some(p) = schedule.densify(it) {
                let before = self.fitter.len();
                self.fitter
                    .densify(&p, cfg.max_gaussians)
                    .map_err(|x| format!("iteration {it}: densifying {before} Gaussians: {x}"))?;
                trained.densifications += 1;
            }
            if schedule.reset_opacity(it) {
                self.fitter.reset_opacity(0.01).map_err(e)?;
            }
            if schedule.rounds.contains(&it) {
                self.vote(it, &mut trained.consensus)?;
            }
            last_it = it;
            if schedule.checkpoint(it) {
                self.save(out, it)?;
                last_saved = Some(it);
            }
            let on_curve = it % 50 == 0 || it == cfg.iterations;
            let measure = on_curve || last_measured.elapsed().as_secs_f64() >= MEASURE_EVERY_S;
            if measure {
                last_measured = Instant::now();
                let l = self.fitter.losses().map_err(e)?;
                trained.last_loss = l.photometric + l.feature + l.reg3d;
                if !trained.last_loss.is_finite() {
                    return Err(format!(
                        "iteration {it}: the loss is {}; stopping ({})",
                        trained.last_loss,
                        kept(last_saved)
                    ));
                }
                let rgb = self.fitter.last_render().map_err(e)?;
                last_psnr = psnr(&to_rgb8(&rgb), &scene.images[v]).map_err(|x| x.to_string())?;
            }
            progress(IterStats {
                iteration: it,
                loss: trained.last_loss,
                psnr: last_psnr,
                measured: measure,
                on_curve,
                seconds: it_start.elapsed().as_secs_f64(),
                gaussians: self.fitter.len(),
                intersections: step.intersections,
                pixels: w * h,
            });
        }
        self.save(out, last_it)?;
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(format!(
                "interrupted after iteration {last_it}; the checkpoint in {} continues it (--resume)",
                out.display()
            ));
        }
        Ok(trained)
    }

    /// Evaluation on the training views (PSNR, SSIM, the label scores), the renders, the
    /// label pairs for `sago-eval run`, the point cloud with its D identity features, the
    /// codebook and the objects. The summary's times are the caller's.
    fn outputs(
        &mut self,
        scene: &FitScene,
        out: &Path,
        trained: &Trained,
    ) -> Result<FitSummary, String> {
        let e = |e: sago_engine::Error| e.to_string();
        let (cfg, ctx, rgb_only) = (self.cfg, self.ctx, self.rgb_only);
        let (w, h) = (scene.width, scene.height);
        let px = (w * h) as usize;
        let views = scene.cameras.len();
        let n = self.fitter.len();
        std::fs::create_dir_all(out.join("renders"))
            .map_err(|x| format!("{}: {x}", out.display()))?;
        // Label pairs for `sago-eval run` (cross-scene identity), when the scene has GT masks.
        let labels_dir = out.join(sago_engine::metrics::run::LABELS_DIR);
        let write_labels = !rgb_only && scene.instances.is_some();
        if write_labels {
            std::fs::create_dir_all(&labels_dir)
                .map_err(|x| format!("{}: {x}", labels_dir.display()))?;
        }
        let (mut psnr_sum, mut ssim_sum) = (0.0, 0.0);
        let mut lm = vec![];
        // The overview's views (evenly spaced), their renders and identity maps, and each
        // GT instance's pixels per rendered code over every view.
        let shown: Vec<usize> = (0..OVERVIEW_VIEWS.min(views))
            .map(|i| i * views / OVERVIEW_VIEWS.min(views))
            .collect();
        let mut overview: Vec<(usize, Vec<u8>, Vec<u32>)> = vec![];
        let mut instance_codes: std::collections::BTreeMap<(u32, u32), u64> = Default::default();
        for (v, image) in scene.images.iter().enumerate() {
            let rgb = self
                .fitter
                .render(v, (!rgb_only).then_some(&self.ids))
                .map_err(e)?;
            let rgb8 = to_rgb8(&rgb);
            psnr_sum += psnr(&rgb8, image).map_err(|x| x.to_string())?;
            ssim_sum += ssim(&rgb8, image, w as usize, h as usize, 3).map_err(|x| x.to_string())?;
            let png = |name: String, data: &[u8]| {
                sago_datasets::image_io::write_png(&out.join("renders").join(name), w, h, 3, data)
                    .map_err(|x| x.to_string())
            };
            png(format!("rgb_{v:04}.png"), &rgb8)?;
            if rgb_only {
                if shown.contains(&v) {
                    overview.push((v, rgb8, vec![]));
                }
                continue;
            }
            let id: Vec<u32> = ctx.download_vec(&self.ids, px).map_err(e)?;
            for (&g, &c) in self.instances[v].iter().zip(&id) {
                if g != 0 {
                    *instance_codes.entry((g, c)).or_default() += 1;
                }
            }
            let pred: Vec<u32> = id
                .iter()
                .map(|&c| if c == BACKGROUND_ID { 0 } else { c + 1 })
                .collect();
            lm.push(
                label_metrics(&self.instances[v], &pred, &LabelOptions::default())
                    .map_err(|x| x.to_string())?,
            );
            let idc: Vec<u8> = id.iter().flat_map(|&c| crate::palette(c)).collect();
            png(format!("id_{v:04}.png"), &idc)?;
            if write_labels {
                use sago_engine::metrics::run::{GT_SUFFIX, PRED_SUFFIX};
                let u16s =
                    |x: &[u32]| -> Vec<u16> { x.iter().map(|&v| v.min(65_535) as u16).collect() };
                for (suffix, data) in [(GT_SUFFIX, &self.instances[v]), (PRED_SUFFIX, &pred)] {
                    let path = labels_dir.join(format!("{v:04}{suffix}"));
                    sago_datasets::image_io::write_png_u16(&path, w, h, &u16s(data))
                        .map_err(|x| x.to_string())?;
                }
            }
            if shown.contains(&v) {
                overview.push((v, rgb8, id));
            }
        }
        // Each GT instance drawn in the colour of the code the fit renders most over it.
        let mut majority: std::collections::BTreeMap<u32, (u32, u64)> = Default::default();
        for (&(g, c), &n) in &instance_codes {
            let best = majority.entry(g).or_insert((c, 0));
            if n > best.1 {
                *best = (c, n);
            }
        }
        let gt_colour = |g: u32| match g {
            0 => crate::palette(BACKGROUND_ID),
            g => crate::palette(majority.get(&g).map_or(BACKGROUND_ID, |b| b.0)),
        };
        let tile = |rgb: Vec<u8>| crate::report::SheetTile {
            width: w,
            height: h,
            rgb,
        };
        let rows: Vec<crate::report::SheetRow> = overview
            .into_iter()
            .map(|(v, rgb8, id)| {
                let mut tiles = vec![tile(scene.images[v].clone()), tile(rgb8)];
                let mut text = format!("view {v}: view | render");
                if !id.is_empty() {
                    tiles.push(tile(id.iter().flat_map(|&c| crate::palette(c)).collect()));
                    text += " | identity";
                    if scene.instances.is_some() {
                        let gt = &self.instances[v];
                        tiles.push(tile(gt.iter().flat_map(|&g| gt_colour(g)).collect()));
                        text += " | ground truth";
                        if let Some(m) = lm.get(v) {
                            text += &format!(
                                " (FG-ARI {}, ARI-A {:.3})",
                                m.fg_ari.map_or("n/a".into(), |a| format!("{a:.3}")),
                                m.ari_a
                            );
                        }
                    }
                }
                crate::report::SheetRow {
                    label: vec![crate::report::LabelPart { text, swatch: None }],
                    views: vec![tiles],
                }
            })
            .collect();
        crate::report::write_identity_sheet(&out.join(OVERVIEW_FILE), &rows)?;
        let mean_opt = |f: &dyn Fn(&sago_engine::metrics::LabelMetrics) -> Option<f64>| {
            let vals: Vec<f64> = lm.iter().filter_map(f).collect();
            (!vals.is_empty()).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
        };

        // The point cloud, with the D-dimensional identity features.
        let mut outg = self.fitter.download().map_err(e)?;
        let feats = std::mem::take(&mut outg.features);
        let (channels, d_full) = (self.channels, self.d_full);
        outg.channels = if rgb_only { 0 } else { d_full };
        outg.features = match cfg.identity {
            _ if rgb_only => vec![],
            Identity::Full => feats,
            Identity::Span => {
                let mut f = vec![0f32; n * d_full];
                for i in 0..n {
                    for (j, b) in self.basis.iter().enumerate() {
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
        let mut objects = vec![];
        if !rgb_only {
            crate::npy::write_f32(
                &out.join("codebook.npy"),
                &[self.codes, d_full],
                &self.codebook,
            )
            .map_err(|x| x.to_string())?;
            objects = write_objects(out, &outg, &self.codebook)?;
        }
        Ok(FitSummary {
            iterations: cfg.iterations,
            num_gaussians: n,
            initial_gaussians: self.initial_gaussians,
            densifications: trained.densifications,
            consensus: trained.consensus.clone(),
            seconds: 0.0,
            iters_per_s: 0.0,
            psnr: psnr_sum / views as f64,
            ssim: ssim_sum / views as f64,
            fg_ari: mean_opt(&|m| m.fg_ari),
            ari_a: mean_opt(&|m| Some(m.ari_a)),
            fg_ami: mean_opt(&|m| m.fg_ami),
            ami_a: mean_opt(&|m| Some(m.ami_a)),
            miou: mean_opt(&|m| m.miou),
            final_loss: trained.last_loss,
            train_perf: Default::default(),
            objects,
        })
    }
}

/// Every schedule of a fit, fixed before its first iteration: what each iteration does
/// besides its view step (SPEC §4).
pub struct Schedule {
    iterations: u32,
    sh_degree_interval: u32,
    /// Learning rates: position from `lr_position_init` to `lr_position_final`
    /// log-linearly over the run, times the cameras' extent; the rest constant, in the
    /// fitter's group order (means, log-scales, quaternions, opacity, SH DC, SH rest,
    /// identity features).
    lr_position: (f64, f64),
    lr_rest: [f64; 5],
    /// The identity features' rate at the first and the last iteration.
    lr_feature: (f64, f64),
    /// Densification (clone / split / prune) and its scales; None: off.
    densify: Option<(u32, u32, u32, DensifyParams)>,
    prune_size_after: u32,
    opacity_reset: bool,
    opacity: (u32, u32),
    /// Every how many iterations the 3D regulariser runs (None: off).
    reg3d_interval: Option<u32>,
    /// The iterations of the GOLD consensus rounds.
    pub rounds: Vec<u32>,
    /// Every how many iterations the identity is fitted (1: every one; identity channels
    /// present).
    identity_interval: u32,
    checkpoint_interval: u32,
}

impl Schedule {
    fn new(cfg: &FitConfig, run: &FitRun) -> Result<Schedule, String> {
        Schedule::from_config(cfg, run.extent, run.channels, run.gold, run.lr_feature)
    }

    /// The schedule of `cfg` for a scene of cameras' `extent`, `channels` identity
    /// channels, GOLD supervision or not, identity features at `lr_feature`.
    pub fn from_config(
        cfg: &FitConfig,
        extent: f32,
        channels: usize,
        gold: bool,
        lr_feature: f64,
    ) -> Result<Schedule, String> {
        let densify_on = cfg.densify_interval > 0 && cfg.densify_until > cfg.densify_from;
        let extent = extent as f64;
        Ok(Schedule {
            iterations: cfg.iterations,
            sh_degree_interval: cfg.sh_degree_interval.max(1),
            lr_position: (
                cfg.lr_position_init * extent,
                cfg.lr_position_final * extent,
            ),
            lr_rest: [
                cfg.lr_scaling,
                cfg.lr_rotation,
                cfg.lr_opacity,
                cfg.lr_sh_dc,
                cfg.lr_sh_rest,
            ],
            // The span's scaling (`lr_feature` here) applies to the final rate alike.
            lr_feature: match cfg.lr_feature_final {
                f if f > 0.0 => (lr_feature, lr_feature * f / cfg.lr_feature),
                _ => (lr_feature, lr_feature),
            },
            densify: densify_on.then_some((
                cfg.densify_from,
                cfg.densify_until,
                cfg.densify_interval,
                DensifyParams {
                    grad_threshold: cfg.densify_grad_threshold as f32,
                    clone_scale: (cfg.percent_dense * extent) as f32,
                    min_opacity: cfg.prune_opacity as f32,
                    size_tests: Some((
                        cfg.prune_screen_radius,
                        (cfg.prune_world_scale * extent) as f32,
                    )),
                    grow: true,
                    seed: cfg.seed as u32,
                },
            )),
            prune_size_after: cfg.prune_size_after,
            opacity_reset: densify_on && cfg.opacity_reset_interval > 0,
            opacity: (cfg.opacity_reset_interval, cfg.densify_until),
            reg3d_interval: (channels > 0 && cfg.lambda_3d > 0.0 && cfg.reg3d_interval > 0)
                .then_some(cfg.reg3d_interval),
            rounds: consensus_iterations(cfg, gold && channels > 0)?,
            identity_interval: cfg.identity_interval.max(1),
            checkpoint_interval: cfg.checkpoint_interval,
        })
    }

    /// The SH degree iteration `it` renders with, up to `max`.
    pub fn sh_degree(&self, it: u32, max: u32) -> u32 {
        (it / self.sh_degree_interval).min(max)
    }

    /// The learning rates of iteration `it`, in the fitter's group order.
    pub fn learning_rates(&self, it: u32) -> [f32; 7] {
        let s = (it - 1) as f64 / self.iterations.max(1) as f64;
        let log_linear = |(a, b): (f64, f64)| (a.ln() * (1.0 - s) + b.ln() * s).exp();
        let r = &self.lr_rest;
        [
            log_linear(self.lr_position),
            r[0],
            r[1],
            r[2],
            r[3],
            r[4],
            log_linear(self.lr_feature),
        ]
        .map(|x| x as f32)
    }

    /// The densification after iteration `it`, if one is due: every interval after its
    /// start and before its end, never at the last iteration (new Gaussians would go out
    /// untrained); the size tests only after `prune_size_after`.
    pub fn densify(&self, it: u32) -> Option<DensifyParams> {
        let (from, until, interval, p) = self.densify?;
        let due = it > from && it < until && it.is_multiple_of(interval) && it < self.iterations;
        due.then(|| DensifyParams {
            size_tests: p.size_tests.filter(|_| it > self.prune_size_after),
            seed: p.seed ^ it.wrapping_mul(0x9e37_79b9),
            ..p
        })
    }

    /// Whether iteration `it` resets the opacities: every `opacity_reset_interval` while
    /// densifying (before `densify_until`), and at least [`OPACITY_RECOVERY_ITERATIONS`]
    /// before the end.
    pub fn reset_opacity(&self, it: u32) -> bool {
        let (interval, until) = self.opacity;
        self.opacity_reset
            && it < until
            && it.is_multiple_of(interval)
            && it + OPACITY_RECOVERY_ITERATIONS <= self.iterations
    }

    /// Whether the 3D regulariser runs at iteration `it` (an identity iteration).
    pub fn regularise(&self, it: u32) -> bool {
        self.identity(it) && self.reg3d_interval.is_some_and(|k| it.is_multiple_of(k))
    }

    /// Whether iteration `it` fits the identity (else colour alone, features unchanged).
    pub fn identity(&self, it: u32) -> bool {
        it.is_multiple_of(self.identity_interval)
    }

    /// Whether a checkpoint is written after iteration `it` (the last one always is).
    pub fn checkpoint(&self, it: u32) -> bool {
        self.checkpoint_interval > 0 && it.is_multiple_of(self.checkpoint_interval)
    }
}

/// How far the cameras spread: 1.1 times the largest distance of a camera centre from
/// their mean (at least 1e-3).
fn camera_extent(cams: &[Camera]) -> f32 {
    let centres: Vec<[f32; 3]> = cams.iter().map(camera_centre).collect();
    let n = centres.len().max(1) as f32;
    let mean_c: [f32; 3] = std::array::from_fn(|k| centres.iter().map(|c| c[k]).sum::<f32>() / n);
    1.1 * centres
        .iter()
        .map(|c| {
            (0..3)
                .map(|k| (c[k] - mean_c[k]).powi(2))
                .sum::<f32>()
                .sqrt()
        })
        .fold(0.0f32, f32::max)
        .max(1e-3)
}

/// A camera's centre in world coordinates.
fn camera_centre(c: &Camera) -> [f32; 3] {
    let v = &c.viewmat;
    std::array::from_fn(|k| -(v[0][k] * v[0][3] + v[1][k] * v[1][3] + v[2][k] * v[2][3]))
}

/// The Gaussians a fit starts from, and its first iteration: the checkpoint's when resumed;
/// else the scene's points (`init_points`) or a random start that suits the capture,
/// coloured by the pixels they project to, with 3-NN scales capped at `init_max_radius`
/// pixels of any view and small random identity features.
fn initial_gaussians(
    scene: &FitScene,
    cfg: &FitConfig,
    channels: usize,
    extent: f32,
    resume: Option<&Checkpoint>,
    rng: &mut rand_pcg::Pcg64,
) -> Result<(GaussiansHost, u32), String> {
    let views = scene.cameras.len().max(1);
    let centres: Vec<[f32; 3]> = scene.cameras.iter().map(camera_centre).collect();
    let mean_c: [f32; 3] =
        std::array::from_fn(|k| centres.iter().map(|c| c[k]).sum::<f32>() / views as f32);
    let (xyz, rgb): (Vec<[f32; 3]>, Vec<[u8; 3]>) = match &scene.points {
        Some((x, c)) if !x.is_empty() && cfg.init_points => (x.clone(), c.clone()),
        _ => {
            let n = match cfg.random_init_points {
                0 => auto_init_points(&scene.cameras),
                n => n,
            };
            // A cube of side `extent` around what the cameras look at, or around the
            // cameras when they do not converge on one point.
            let axes: Vec<([f32; 3], [f32; 3])> = scene
                .cameras
                .iter()
                .zip(&centres)
                .map(|(c, o)| (*o, [c.viewmat[2][0], c.viewmat[2][1], c.viewmat[2][2]]))
                .collect();
            let centre = look_at_point(&axes).unwrap_or(mean_c);
            let x = random_points_in_views(&scene.cameras, centre, extent, n, rng);
            let c = colours_from_views(&x, &scene.cameras, &scene.images);
            (x, c)
        }
    };
    let n = xyz.len();
    // A resumed fit replaces these initial values with the checkpoint's.
    let dists = if resume.is_some() {
        vec![1.0; xyz.len()]
    } else {
        let mut d = knn3_mean_dist(&xyz);
        cap_initial_scales(&xyz, &mut d, &scene.cameras, cfg.init_max_radius as f32);
        d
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
    let Some(ck) = resume else {
        return Ok((g, 1));
    };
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
    Ok((g, ck.iteration + 1))
}

/// A run's overview picture: for a few views, the view, its render, its identity map and
/// the ground truth, each instance in the colour of the code the fit renders most over it
/// (the background in the background's): where the fit is right the last two agree.
pub const OVERVIEW_FILE: &str = "overview.png";

/// Views in [`OVERVIEW_FILE`], evenly spaced.
pub const OVERVIEW_VIEWS: usize = 3;

/// Folder of a run's objects: one INRIA `.ply` per code (and the background) with the
/// Gaussians of that code ([`gaussian_codes`]).
pub const OBJECTS_DIR: &str = "objects";

/// The point cloud coloured by identity: each Gaussian's colour is its code's palette
/// colour (the background's for background Gaussians), no higher SH bands, no identity
/// channels: any splat viewer shows it as the segmentation.
pub const IDENTITY_PLY: &str = "point_cloud_identity.ply";

/// Each Gaussian's code: the nearest of the `codebook` ([C][D]) rows to its identity
/// features (`g.features`, D per Gaussian), or [`BACKGROUND_ID`] where the zero feature is
/// nearer, by the identity maps' own rule (`render_ids`'s CPU twin, every Gaussian opaque).
pub fn gaussian_codes(g: &GaussiansHost, codebook: &[f32]) -> Vec<u32> {
    if g.channels == 0 {
        return vec![BACKGROUND_ID; g.len()];
    }
    let opaque = vec![0.0f32; g.len()];
    sago_engine::reference::render_ids::render_ids(&g.features, &opaque, codebook, g.channels)
        .into_iter()
        .map(|(c, _, _)| c)
        .collect()
}

/// The file of one code's Gaussians (None: the background's) in [`OBJECTS_DIR`].
pub fn object_file(code: Option<u32>) -> String {
    match code {
        Some(c) => format!("code_{c:02}.ply"),
        None => "background.ply".to_string(),
    }
}

/// Writes `RUN/objects/` (each code's Gaussians as `code_CC.ply`, the background's as
/// `background.ply`; the folder replaced whole, so no file of an earlier run stays) and
/// `RUN/point_cloud_identity.ply`. Returns each part's code (None: the background) and
/// Gaussian count.
fn write_objects(
    out: &Path,
    g: &GaussiansHost,
    codebook: &[f32],
) -> Result<Vec<(Option<u32>, usize)>, String> {
    let codes = gaussian_codes(g, codebook);
    let mut parts: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for (i, &c) in codes.iter().enumerate() {
        parts.entry(c).or_default().push(i);
    }
    let k = g.sh_coeffs();
    let d = g.channels;
    let select = |idx: &[usize]| GaussiansHost {
        means: idx.iter().map(|&i| g.means[i]).collect(),
        log_scales: idx.iter().map(|&i| g.log_scales[i]).collect(),
        quats: idx.iter().map(|&i| g.quats[i]).collect(),
        opacity_logits: idx.iter().map(|&i| g.opacity_logits[i]).collect(),
        sh_degree: g.sh_degree,
        sh: idx
            .iter()
            .flat_map(|&i| g.sh[i * k * 3..(i + 1) * k * 3].iter().copied())
            .collect(),
        channels: d,
        features: idx
            .iter()
            .flat_map(|&i| g.features[i * d..(i + 1) * d].iter().copied())
            .collect(),
    };
    let io = |p: &Path, x: std::io::Error| format!("{}: {x}", p.display());
    let dir = out.join(OBJECTS_DIR);
    let partial = out.join(format!("{OBJECTS_DIR}.partial"));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|x| io(&partial, x))?;
    }
    std::fs::create_dir_all(&partial).map_err(|x| io(&partial, x))?;
    let mut written = vec![];
    for (&c, idx) in &parts {
        let code = (c != BACKGROUND_ID).then_some(c);
        crate::ply::write_ply(&partial.join(object_file(code)), &select(idx))
            .map_err(|x| x.to_string())?;
        written.push((code, idx.len()));
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|x| io(&dir, x))?;
    }
    std::fs::rename(&partial, &dir).map_err(|x| io(&dir, x))?;
    // Identity colours: DC only, so every view shows the code's colour.
    let mut coloured = GaussiansHost {
        sh_degree: 0,
        sh: Vec::with_capacity(g.len() * 3),
        channels: 0,
        features: vec![],
        ..g.clone()
    };
    for &c in &codes {
        let rgb = crate::palette(c);
        coloured
            .sh
            .extend(rgb.map(|v| (v as f32 / 255.0 - 0.5) / SH_C0));
    }
    crate::ply::write_ply(&out.join(IDENTITY_PLY), &coloured).map_err(|x| x.to_string())?;
    Ok(written)
}

/// The iterations of `gold_consensus` (each fraction of the run rounded, within 1..the last
/// iteration); none unless `on` (GOLD supervision with identity channels).
fn consensus_iterations(cfg: &FitConfig, on: bool) -> Result<Vec<u32>, String> {
    if let Some(f) = cfg.gold_consensus.iter().find(|f| !(0.0..1.0).contains(*f)) {
        return Err(format!(
            "config gold_consensus: fractions of the run in [0, 1) expected, got {f}"
        ));
    }
    if !on {
        return Ok(vec![]);
    }
    Ok(cfg
        .gold_consensus
        .iter()
        .map(|f| ((f * cfg.iterations as f64).round() as u32).clamp(1, cfg.iterations.max(1)))
        .collect())
}

/// The least share of labelled pixels the fit must render with their mask's code for a
/// consensus round to vote: below it the fit has not learned the labels yet, and votes
/// would hand every mask the few codes it renders so far. Measured on lavapipe: the
/// section-supervised fit test (48 px, 300 iterations) renders 0.408 at its first round,
/// iteration 99, and voting there lost every object to one code (FG-ARI 0.000 against 0.914
/// without); the demo renders 0.476 at its first round, iteration 198, and voting there
/// gave FG-ARI 0.487 against 0.326 with that round skipped (labels from prototypes pooled
/// by pixels, `lambda_feature` 0.01). Between the two, near neither. With the current
/// labels and defaults the demo's four rounds see 0.26, 0.42, 0.58 and 0.69: the last two
/// vote.
pub const CONSENSUS_MIN_AGREEMENT: f64 = 0.45;

/// One consensus round: each view rendered, and when the fit renders at least
/// [`CONSENSUS_MIN_AGREEMENT`] of the labelled pixels with their mask's code, each of its
/// `k` masks given the code rendered most over the pixels it takes ([`mask_votes`]; a mask
/// with no pixel or no rendered code keeps its own) and the new codes set in the fitter.
/// Returns how many masks changed code and the agreement.
fn consensus_codes(
    fitter: &mut Fitter,
    ids: &sago_engine::Buffer,
    masks: &[Vec<f32>],
    k: usize,
    px: usize,
    codes: &mut [Vec<u32>],
) -> Result<(usize, f64), String> {
    let e = |x: sago_engine::Error| x.to_string();
    let mut proposed = Vec::with_capacity(masks.len());
    let (mut agree, mut counted) = (0u64, 0u64);
    for (v, (m, c)) in masks.iter().zip(codes.iter()).enumerate() {
        fitter.render(v, Some(ids)).map_err(e)?;
        let rendered: Vec<u32> = fitter.context().download_vec(ids, px).map_err(e)?;
        let owners = mask_owners(m, k, px);
        for (&r, o) in rendered.iter().zip(&owners) {
            if let (true, Some(j)) = (r != BACKGROUND_ID, *o) {
                counted += 1;
                agree += (c[j] == r) as u64;
            }
        }
        proposed.push(mask_votes(&owners, k, &rendered, c));
    }
    let agreement = agree as f64 / counted.max(1) as f64;
    if agreement < CONSENSUS_MIN_AGREEMENT {
        return Ok((0, agreement));
    }
    let mut changed = 0;
    for (v, (new, c)) in proposed.into_iter().zip(codes.iter_mut()).enumerate() {
        changed += new.iter().zip(c.iter()).filter(|(a, b)| a != b).count();
        fitter.set_view_codes(v, &new).map_err(e)?;
        *c = new;
    }
    Ok((changed, agreement))
}

/// Each of `k` masks' most rendered code over the pixels it takes (`owners`, per pixel,
/// from [`mask_owners`]); `rendered` per pixel, [`BACKGROUND_ID`] where no code is drawn
/// (not a vote). Masks without votes keep `old`'s code; ties go to the smaller code.
fn mask_votes(owners: &[Option<usize>], k: usize, rendered: &[u32], old: &[u32]) -> Vec<u32> {
    let mut votes: Vec<std::collections::BTreeMap<u32, u64>> =
        vec![std::collections::BTreeMap::new(); k];
    for (&c, o) in rendered.iter().zip(owners) {
        if let (true, Some(j)) = (c != BACKGROUND_ID, *o) {
            *votes[j].entry(c).or_default() += 1;
        }
    }
    votes
        .iter()
        .zip(old)
        .map(|(vs, &o)| {
            vs.iter()
                .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                .map_or(o, |(&c, _)| c)
        })
        .collect()
}

/// The mask each of `px` pixels belongs to, of `k` soft masks [K][P]: its most probable
/// (the first of equals; the GOLD masks are u8, so equals are common), None where every
/// mask is 0 or where the background, the share 1 − Σ masks that no mask takes, is more
/// probable still (labels keep only the object slots' masks, so GOLD's background is what
/// they leave).
fn mask_owners(masks: &[f32], k: usize, px: usize) -> Vec<Option<usize>> {
    (0..px)
        .map(|p| {
            let best = (0..k).fold(None, |b: Option<usize>, j| match b {
                Some(i) if masks[i * px + p] >= masks[j * px + p] => Some(i),
                _ if masks[j * px + p] > 0.0 => Some(j),
                b => b,
            });
            let taken: f32 = (0..k).map(|j| masks[j * px + p]).sum();
            best.filter(|&i| masks[i * px + p] >= 1.0 - taken)
        })
        .collect()
}

/// `k` soft masks of `px` pixels made one-hot: each pixel wholly to its [`mask_owners`]
/// mask, none where every mask is 0.
fn harden(masks: &[f32], k: usize, px: usize) -> Vec<f32> {
    let mut out = vec![0f32; k * px];
    for (p, o) in mask_owners(masks, k, px).into_iter().enumerate() {
        if let Some(j) = o {
            out[j * px + p] = 1.0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{
        auto_init_points, cap_initial_scales, colours_from_views, consensus_iterations,
        depth_in_view, harden, look_at_point, mask_owners, mask_votes, random_points_in_views,
        FitConfig,
    };
    use rand::SeedableRng;
    use sago_engine::raster::Camera;
    use sago_engine::raster::BACKGROUND_ID;

    #[test]
    fn each_mask_takes_the_code_rendered_most_over_its_pixels() {
        // Two masks of six pixels: mask 0 takes pixels 0-2 (rendered 4, 4, 7), mask 1
        // pixels 3-5 (rendered 7, background, 2: a tie of 7 and 2 goes to 2). A third
        // mask takes no pixel and keeps its code.
        let m = [
            0.9, 0.8, 0.6, 0.1, 0.2, 0.0, //
            0.1, 0.2, 0.4, 0.9, 0.8, 1.0, //
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let rendered = [4, 4, 7, 7, BACKGROUND_ID, 2];
        let owners = mask_owners(&m, 3, 6);
        assert_eq!(mask_votes(&owners, 3, &rendered, &[1, 1, 5]), [4, 2, 5]);
        // Nothing rendered: every mask keeps its code.
        assert_eq!(
            mask_votes(&owners, 3, &[BACKGROUND_ID; 6], &[1, 3, 5]),
            [1, 3, 5]
        );
    }

    #[test]
    fn consensus_rounds_are_fractions_of_the_run() {
        let cfg = FitConfig {
            iterations: 600,
            gold_consensus: vec![0.5, 0.75, 0.0],
            ..FitConfig::default()
        };
        assert_eq!(consensus_iterations(&cfg, true).unwrap(), [300, 450, 1]);
        assert!(consensus_iterations(&cfg, false).unwrap().is_empty());
        let bad = FitConfig {
            gold_consensus: vec![1.0],
            ..cfg
        };
        let err = consensus_iterations(&bad, true).unwrap_err();
        assert!(
            err.contains("gold_consensus") && err.contains("[0, 1)"),
            "{err}"
        );
    }

    #[test]
    fn hardened_masks_give_each_pixel_to_its_most_probable_mask() {
        // Three masks of four pixels: a clear winner, a tie (the first wins), all zero, and
        // a winner below one half.
        let m = [
            0.7, 0.4, 0.0, 0.2, //
            0.2, 0.4, 0.0, 0.45, //
            0.1, 0.2, 0.0, 0.35,
        ];
        let h = harden(&m, 3, 4);
        assert_eq!(
            h,
            [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
        );
        assert!(harden(&[], 0, 0).is_empty());
        // Masks that leave a share to the background: 0.3 + 0.1 leaves 0.6, more than
        // either takes, so the pixel is background; 0.4 + 0.25 leaves 0.35, and the first
        // mask keeps it.
        let m = [0.3, 0.4, 0.1, 0.25];
        assert_eq!(mask_owners(&m, 2, 2), [None, Some(0)]);
        assert_eq!(harden(&m, 2, 2), [0.0, 1.0, 0.0, 0.0]);
    }

    /// A w×h camera at `centre` looking at the origin along −x (from +x) or +z.
    fn cam_at(w: u32, h: u32, from_x: bool) -> Camera {
        // Rows of the world-to-camera rotation, then t = −R c with c 4 units out.
        let (r, c): ([[f32; 3]; 3], [f32; 3]) = if from_x {
            (
                [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]],
                [4.0, 0.0, 0.0],
            )
        } else {
            (
                [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
                [0.0, 0.0, 4.0],
            )
        };
        let t: [f32; 3] = std::array::from_fn(|i| -(0..3).map(|k| r[i][k] * c[k]).sum::<f32>());
        Camera {
            width: w,
            height: h,
            fx: 0.8 * w as f32,
            fy: 0.8 * w as f32,
            cx: 0.5 * w as f32,
            cy: 0.5 * h as f32,
            viewmat: [
                [r[0][0], r[0][1], r[0][2], t[0]],
                [r[1][0], r[1][1], r[1][2], t[1]],
                [r[2][0], r[2][1], r[2][2], t[2]],
                [0.0, 0.0, 0.0, 1.0],
            ],
            near: 0.01,
        }
    }

    #[test]
    fn no_opacity_reset_near_the_end() {
        use super::{FitConfig, Schedule};
        let cfg = |iterations| FitConfig {
            iterations,
            ..FitConfig::default()
        };
        // The identity is fitted at the iterations divisible by its interval; 0 means 1.
        for (k, want) in [(0, 6), (1, 6), (3, 2), (7, 0)] {
            let c = FitConfig {
                identity_interval: k,
                ..cfg(6)
            };
            let sc = Schedule::from_config(&c, 1.0, 4, false, 0.01).unwrap();
            assert_eq!((1..=6).filter(|&i| sc.identity(i)).count(), want, "{k}");
            // The regulariser only where the identity is fitted.
            assert!((1..=6).all(|i| !sc.regularise(i) || sc.identity(i)));
        }
        let opacity_reset_due = |cfg: &FitConfig, it| {
            Schedule::from_config(cfg, 1.0, 0, false, 0.01)
                .unwrap()
                .reset_opacity(it)
        };
        // The default schedule of a 30 000-iteration fit: every 3 000 before 15 000.
        let due: Vec<u32> = (1..=30_000)
            .filter(|&i| opacity_reset_due(&cfg(30_000), i))
            .collect();
        assert_eq!(due, vec![3000, 6000, 9000, 12_000]);
        // A 3 000-iteration fit never resets at its last iteration; 3 500 still does.
        assert!(!(1..=3000).any(|i| opacity_reset_due(&cfg(3000), i)));
        assert!(opacity_reset_due(&cfg(3500), 3000));
        let off = FitConfig {
            opacity_reset_interval: 0,
            ..cfg(30_000)
        };
        assert!(!(1..=30_000).any(|i| opacity_reset_due(&off, i)));
    }

    #[test]
    fn the_random_start_suits_the_views() {
        assert_eq!(auto_init_points(&[cam_at(64, 64, true)]), 2048);
        assert_eq!(auto_init_points(&[cam_at(8, 8, true)]), 1_000);
        assert_eq!(auto_init_points(&[cam_at(1000, 900, true)]), 100_000);
        assert_eq!(auto_init_points(&[]), 1_000);
        let cams = [cam_at(48, 40, true), cam_at(48, 40, false)];
        // The origin is in front of both cameras, at the centre of each image.
        assert_eq!(depth_in_view(&cams[0], [0.0; 3]), Some(4.0));
        assert_eq!(depth_in_view(&cams[1], [0.0; 3]), Some(4.0));
        assert_eq!(depth_in_view(&cams[1], [0.0, 0.0, 5.0]), None, "behind");
        // A cube 12 units wide: most of it lies outside one view or the other.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let pts = random_points_in_views(&cams, [0.0; 3], 12.0, 500, &mut rng);
        assert_eq!(pts.len(), 500);
        for p in &pts {
            assert!(cams.iter().all(|c| depth_in_view(c, *p).is_some()), "{p:?}");
        }
        // Scales: large ones are capped to two tiles' radius in each view that sees them;
        // a point no view sees keeps its own.
        const MAX_INIT_RADIUS_PX: f32 = 32.0;
        let mut scales = vec![5.0f32; pts.len()];
        cap_initial_scales(&pts, &mut scales, &cams, MAX_INIT_RADIUS_PX);
        for (p, s) in pts.iter().zip(&scales) {
            for c in &cams {
                let z = depth_in_view(c, *p).unwrap();
                let radius_px = 3.0 * s * c.fx / z;
                assert!(radius_px <= MAX_INIT_RADIUS_PX * 1.0001, "{radius_px} px");
            }
        }
        let mut hidden = vec![5.0f32];
        cap_initial_scales(
            &[[0.0, 0.0, 9.0]],
            &mut hidden,
            &cams[1..],
            MAX_INIT_RADIUS_PX,
        );
        assert_eq!(hidden, vec![5.0]);
        // Small scales stay as they are.
        let mut small = vec![1e-3f32];
        cap_initial_scales(&[[0.0; 3]], &mut small, &cams, MAX_INIT_RADIUS_PX);
        assert_eq!(small, vec![1e-3]);
    }

    #[test]
    fn random_points_take_the_colours_of_the_pixels_they_project_to() {
        let cams = [cam_at(48, 40, true), cam_at(48, 40, false)];
        // View 0 red, view 1 blue, except view 1's centre pixel (where the origin lands).
        let mut blue = [0u8, 0, 200].repeat(48 * 40);
        let centre = 3 * (20 * 48 + 24);
        blue[centre..centre + 3].copy_from_slice(&[10, 250, 30]);
        let images = vec![[240u8, 0, 0].repeat(48 * 40), blue];
        // The origin: the mean of red and the marked pixel.
        assert_eq!(
            colours_from_views(&[[0.0; 3]], &cams, &images),
            vec![[125, 125, 15]]
        );
        // Outside view 0's image and behind view 1, and behind both: mid-grey.
        assert_eq!(
            colours_from_views(&[[0.0, 0.0, 9.0], [9.0, 0.0, 9.0]], &cams, &images),
            vec![[128; 3], [128; 3]]
        );
        // A short image (a corrupt view) is skipped, not indexed past its end.
        let short = vec![vec![1u8; 3], [0u8, 0, 200].repeat(48 * 40)];
        assert_eq!(
            colours_from_views(&[[0.0; 3]], &cams, &short),
            vec![[0, 0, 200]]
        );
    }

    /// Cameras at `centres`, each with its optical axis towards `target`.
    fn aimed(centres: &[[f32; 3]], target: [f32; 3]) -> Vec<([f32; 3], [f32; 3])> {
        centres
            .iter()
            .map(|c| {
                let d: [f32; 3] = std::array::from_fn(|k| target[k] - c[k]);
                let n = d.iter().map(|x| x * x).sum::<f32>().sqrt();
                (*c, d.map(|x| x / n))
            })
            .collect()
    }

    #[test]
    fn an_orbit_looks_at_its_centre() {
        // A half orbit, as in the fox capture: the centroid of the cameras is off the target.
        let target = [0.5, -2.0, 1.0];
        let centres: Vec<[f32; 3]> = (0..12)
            .map(|i| {
                let a = std::f32::consts::PI * i as f32 / 11.0;
                [
                    target[0] + 4.0 * a.cos(),
                    target[1] + 4.0 * a.sin(),
                    target[2] + 0.3 * i as f32,
                ]
            })
            .collect();
        let x = look_at_point(&aimed(&centres, target)).expect("an orbit converges");
        for k in 0..3 {
            assert!((x[k] - target[k]).abs() < 1e-3, "{x:?} against {target:?}");
        }
    }

    #[test]
    fn parallel_or_outward_axes_have_no_look_at_point() {
        // A forward-facing sweep: every camera looks along +z.
        let sweep: Vec<([f32; 3], [f32; 3])> = (0..10)
            .map(|i| ([i as f32 * 0.1, 0.0, 0.0], [0.0, 0.0, 1.0]))
            .collect();
        assert_eq!(look_at_point(&sweep), None);
        // An orbit looking outwards: the axes meet behind every camera.
        let centres: Vec<[f32; 3]> = (0..8)
            .map(|i| {
                let a = std::f32::consts::TAU * i as f32 / 8.0;
                [2.0 * a.cos(), 2.0 * a.sin(), 0.0]
            })
            .collect();
        let out: Vec<_> = aimed(&centres, [0.0; 3])
            .into_iter()
            .map(|(c, d)| (c, d.map(|x| -x)))
            .collect();
        assert_eq!(look_at_point(&out), None);
        assert_eq!(look_at_point(&[]), None);
        assert_eq!(look_at_point(&sweep[..1]), None);
    }
}
