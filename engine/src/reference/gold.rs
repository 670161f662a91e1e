//! CPU twin of the GOLD forward pass ([`crate::gold::GoldModel::forward`]), written
//! directly from SPEC §5 with plain indexing (no index maps), on the nn references
//! (f64 accumulation). Deterministic mode only.

use super::nn as r;
use crate::gold::{position_grid, GoldWeights, CNN_RELU, DEC, ENC};
use crate::nn::{Act, SoftmaxMode};

/// Outputs of the reference forward, same shapes as [`crate::gold::GoldForward`].
#[derive(Clone, Debug)]
pub struct GoldOutputs {
    pub feat: Vec<f32>,
    pub attn: Vec<f32>,
    pub logits: Vec<f32>,
    pub codes: Vec<usize>,
    pub s_int: Vec<f32>,
    pub s_ext: Vec<f32>,
    pub s_bck: Vec<f32>,
    pub masks: Vec<f32>,
    pub recon: Vec<f32>,
    pub target: Vec<f32>,
    /// Posterior (μ, log σ²) rows: extrinsics [K−1][2 ext], background [2 bck].
    pub ext_post: Vec<f32>,
    pub bck_post: Vec<f32>,
    /// Background decoder output [N][F+1] (features f_0 and alpha logit).
    pub out_bck: Vec<f32>,
}

fn mlp2(w: &GoldWeights, name: &str, x: &[f32]) -> Vec<f32> {
    let get = |s: &str| w.get(&format!("{name}.{s}"));
    let h0 = w.tensors[&format!("{name}.0.weight")].shape[0];
    let h1 = w.tensors[&format!("{name}.2.weight")].shape[0];
    let h = r::linear(x, get("0.weight"), Some(get("0.bias")), h0, Act::Relu);
    r::linear(&h, get("2.weight"), Some(get("2.bias")), h1, Act::None)
}

fn ln(w: &GoldWeights, name: &str, x: &[f32], n: usize) -> Vec<f32> {
    let g = w.get(&format!("{name}.weight"));
    let b = w.get(&format!("{name}.bias"));
    r::layer_norm(x, n, Some((g, b)), w.config.ln_eps).0
}

fn softmax_rows(x: &[f32], cols: usize, tau: f32, gumbel: Option<u32>) -> Vec<f32> {
    r::softmax(
        x,
        x.len() / cols,
        cols,
        1,
        SoftmaxMode::Softmax { tau, gumbel },
    )
}

fn matmul(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let s: f64 = (0..k)
                .map(|t| a[i * k + t] as f64 * b[t * n + j] as f64)
                .sum();
            c[i * n + j] = s as f32;
        }
    }
    c
}

/// Deterministic forward of one image [3][H][W] (RGB in [0, 1]), `patch` backbone.
pub fn forward(w: &GoldWeights, image: &[f32], h: usize, wd: usize) -> GoldOutputs {
    forward_with(w, image, h, wd, None)
}

/// Deterministic forward with the `dino-vitb8` backbone: the ViT's features
/// ([`vit_forward`]) are the target and, unless the config says `cnn`, the slot-attention
/// input.
pub fn forward_vit(
    w: &GoldWeights,
    vit: &crate::gold::vit::VitWeights,
    image: &[f32],
    h: usize,
    wd: usize,
) -> GoldOutputs {
    let features = vit_forward(vit, image, h, wd);
    forward_features(w, image, h, wd, Some(&features), None, None)
}

/// The forward sampled from a seed as the training forward: Gumbel noise in the π softmaxes
/// ([`crate::gold::train::gumbel_seed`]) and reparameterised Gaussian priors and posteriors
/// ([`crate::gold::train::sample_seed`]); None: deterministic. At the config's τ.
pub fn forward_with(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    seed: Option<u32>,
) -> GoldOutputs {
    forward_features(w, image, h, wd, None, seed, None)
}

/// The forward with given backbone features [N][F] (`dino-vitb8`), or the `patch` target
/// when None; the initial slots drawn from `init`, or from `init_seed(seed)` when None (as
/// [`crate::gold::train::GoldTrainable::forward_init`]).
pub fn forward_features(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    features: Option<&[f32]>,
    seed: Option<u32>,
    init: Option<u32>,
) -> GoldOutputs {
    forward_core(w, image, h, wd, features, seed, init, None).0
}

/// Slot states [K][ext] and logits [K][C]: the initial ones and those entering the last
/// iteration.
struct SlotStates {
    init: (Vec<f32>, Vec<f32>),
    pre_last: (Vec<f32>, Vec<f32>),
}

/// [`forward_features`]; with `frozen` weights θ₀ and `bilevel`, the surrogate whose
/// gradient at θ = θ₀ is the bi-level one: the iterations before the last run at θ₀, and
/// the last one starts from their output plus init(θ) − init(θ₀).
#[allow(clippy::too_many_arguments)]
fn forward_core(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    features: Option<&[f32]>,
    seed: Option<u32>,
    init: Option<u32>,
    frozen: Option<&GoldWeights>,
) -> (GoldOutputs, SlotStates) {
    let cfg = &w.config;
    let gseed = |step: usize| seed.map(|s| crate::gold::train::gumbel_seed(s, step));
    let (k, c, int, ext, slot, f) = (
        cfg.num_slots,
        cfg.num_cls,
        cfg.int_size,
        cfg.ext_size,
        cfg.slot_size(),
        cfg.feat,
    );
    let grid = cfg.grid().unwrap_or(0);
    let n = grid * grid;
    let target = match features {
        Some(fs) => fs.to_vec(),
        None => patch_target(image, h, wd, grid, cfg.target_cells),
    };
    let feat = match features {
        // The ViT features as [F][N].
        Some(fs) if !cfg.uses_cnn() => {
            let mut feat = vec![0.0; f * n];
            for p in 0..n {
                for o in 0..f {
                    feat[o * n + p] = fs[p * f + o];
                }
            }
            feat
        }
        _ => cnn_features(w, image, h, wd),
    };
    // Without a background (`background: false`) slot 0's query is 0 and it draws the
    // constant features 0 with alpha NO_BACKGROUND_ALPHA.
    let bck = cfg.background;
    let s_bck_raw = match bck {
        true => mlp2(w, &format!("{ENC}.enc_bck"), &feat),
        false => vec![],
    };
    let mut tokens = vec![0.0; n * f];
    for o in 0..f {
        for p in 0..n {
            tokens[p * f + o] = feat[o * n + p];
        }
    }
    let emb = mlp2(
        w,
        &format!("{ENC}.mlp"),
        &ln(w, &format!("{ENC}.layer_norm"), &tokens, f),
    );
    let bck_q = match bck {
        true => r::linear(
            &s_bck_raw,
            w.get(&format!("{ENC}.bck_proj.weight")),
            None,
            slot,
            Act::None,
        ),
        false => vec![0.0; slot],
    };

    let sa = format!("{ENC}.savi");
    let inputs = ln(w, &format!("{sa}.norm_inputs"), &emb, f);
    let kmat: Vec<f32> = r::linear(
        &inputs,
        w.get(&format!("{sa}.project_k.weight")),
        None,
        slot,
        Act::None,
    )
    .iter()
    .map(|&v| (v as f64 / (slot as f64).sqrt()) as f32)
    .collect();
    let vmat = r::linear(
        &inputs,
        w.get(&format!("{sa}.project_v.weight")),
        None,
        slot,
        Act::None,
    );
    let protos = w.get(&format!("{ENC}.protos"));
    let protos_hat = r::linear(
        &ln(w, &format!("{sa}.norm_protos"), protos, int),
        w.get(&format!("{sa}.project_p.weight")),
        None,
        int,
        Act::None,
    );
    let ext_mu = w.get(&format!("{sa}.ext_mu"));
    let int_mu = w.get(&format!("{sa}.int_mu"));
    use crate::gold::train::sample_seed;
    use crate::nn::backward::Reparam;
    // The initial slots are always drawn (see `crate::gold::init_seed`).
    let sd0 = init.unwrap_or_else(|| crate::gold::init_seed(seed));
    let mut s_ext = r::reparam(
        ext_mu,
        w.get(&format!("{sa}.ext_log_sigma")),
        &cfg.init_reparam(ext, sample_seed(sd0, 0)),
    );
    let mut logits = r::reparam(
        int_mu,
        w.get(&format!("{sa}.int_log_sigma")),
        &cfg.init_reparam(c, sample_seed(sd0, 1)),
    );
    let init_state = (s_ext.clone(), logits.clone());
    let iterations = cfg.num_iterations;
    let first = match frozen {
        Some(w0) if cfg.bilevel && iterations > 1 => {
            let (_, st0) = forward_core(w0, image, h, wd, features, seed, init, None);
            // sg(s) + init(θ) − sg(init(θ)), in f64 so that θ = θ₀ gives s exactly.
            let shift = |s0: &[f32], now: &[f32], then: &[f32]| -> Vec<f32> {
                s0.iter()
                    .zip(now.iter().zip(then))
                    .map(|(&a, (&b, &c))| (a as f64 + b as f64 - c as f64) as f32)
                    .collect()
            };
            s_ext = shift(&st0.pre_last.0, &s_ext, &st0.init.0);
            logits = shift(&st0.pre_last.1, &logits, &st0.init.1);
            iterations - 1
        }
        _ => 0,
    };
    let mut pre_last = (vec![], vec![]);
    let mut attn = vec![];
    // protos_hat transposed, for h · êᵀ.
    let mut ph_t = vec![0.0; int * c];
    for j in 0..c {
        for t in 0..int {
            ph_t[t * c + j] = protos_hat[j * int + t];
        }
    }
    let gw = |g: &str, p: &str| w.get(&format!("{sa}.{g}.{p}"));
    for it in first..iterations {
        if it + 1 == iterations {
            pre_last = (s_ext.clone(), logits.clone());
        }
        let pi = softmax_rows(&logits, c, cfg.tau, gseed(it));
        let s_int = matmul(&pi, &protos_hat, k, c, int);
        let mut slots = vec![0.0; k * slot];
        slots[..slot].copy_from_slice(&bck_q);
        for kk in 1..k {
            slots[kk * slot..kk * slot + int].copy_from_slice(&s_int[kk * int..(kk + 1) * int]);
            slots[kk * slot + int..(kk + 1) * slot]
                .copy_from_slice(&s_ext[kk * ext..(kk + 1) * ext]);
        }
        let q = r::linear(
            &slots,
            w.get(&format!("{sa}.project_q.weight")),
            None,
            slot,
            Act::None,
        );
        // logits [N][K] = k qᵀ, softmax over slots.
        let mut al = vec![0.0; n * k];
        for p in 0..n {
            for kk in 0..k {
                al[p * k + kk] = (0..slot)
                    .map(|t| kmat[p * slot + t] as f64 * q[kk * slot + t] as f64)
                    .sum::<f64>() as f32;
            }
        }
        let a = softmax_rows(&al, k, 1.0, None);
        let mut upd = vec![0.0f32; k * slot];
        for kk in 0..k {
            let z: f64 = (0..n).map(|p| a[p * k + kk] as f64 + 1e-8).sum();
            for t in 0..slot {
                let v: f64 = (0..n)
                    .map(|p| {
                        ((a[p * k + kk] as f64 + 1e-8) / z) as f32 as f64
                            * vmat[p * slot + t] as f64
                    })
                    .sum();
                upd[kk * slot + t] = v as f32;
            }
        }
        let u_int: Vec<f32> = (0..k)
            .flat_map(|kk| upd[kk * slot..kk * slot + int].to_vec())
            .collect();
        let u_ext: Vec<f32> = (0..k)
            .flat_map(|kk| upd[kk * slot + int..(kk + 1) * slot].to_vec())
            .collect();
        let last = it + 1 == cfg.num_iterations;
        s_ext = r::gru(
            &u_ext,
            &s_ext,
            gw("gru_ext", "weight_ih"),
            gw("gru_ext", "weight_hh"),
            gw("gru_ext", "bias_ih"),
            gw("gru_ext", "bias_hh"),
            ext,
        );
        if !last {
            let res = mlp2(
                w,
                &format!("{sa}.mlp_ext"),
                &ln(w, &format!("{sa}.norm_mlp_ext"), &s_ext, ext),
            );
            s_ext = s_ext.iter().zip(&res).map(|(a, b)| a + b).collect();
        }
        let mut hst = r::gru(
            &u_int,
            &s_int,
            gw("gru_int", "weight_ih"),
            gw("gru_int", "weight_hh"),
            gw("gru_int", "bias_ih"),
            gw("gru_int", "bias_hh"),
            int,
        );
        if !last {
            let res = mlp2(
                w,
                &format!("{sa}.mlp_int"),
                &ln(w, &format!("{sa}.norm_mlp_int"), &hst, int),
            );
            hst = hst.iter().zip(&res).map(|(a, b)| a + b).collect();
        }
        logits = matmul(&hst, &ph_t, k, int, c)
            .iter()
            .map(|&v| (v as f64 / (int as f64).sqrt()) as f32)
            .collect();
        attn = a;
    }
    let ko = k - 1;
    let gamma = logits[c..].to_vec();
    let codes: Vec<usize> = (0..ko)
        .map(|kk| {
            let row = &gamma[kk * c..(kk + 1) * c];
            let mut best = 0;
            for j in 1..c {
                if row[j] > row[best] {
                    best = j;
                }
            }
            best
        })
        .collect();
    let pi = softmax_rows(&gamma, c, cfg.tau, gseed(cfg.num_iterations));
    let s_int = matmul(&pi, protos, ko, c, int);
    let ext_post = mlp2(w, &format!("{ENC}.enc_ext"), &s_ext[ext..]);
    let s_ext_mu: Vec<f32> = match seed {
        Some(sd) => r::reparam(
            &ext_post,
            &ext_post,
            &Reparam::posterior(ko, ext, sample_seed(sd, 2)),
        ),
        None => (0..ko)
            .flat_map(|kk| ext_post[kk * 2 * ext..kk * 2 * ext + ext].to_vec())
            .collect(),
    };
    let bck_post = match bck {
        true => mlp2(w, &format!("{ENC}.bck2lat"), &s_bck_raw),
        false => vec![],
    };
    let s_bck = match (bck, seed) {
        (false, _) => vec![],
        (true, Some(sd)) => r::reparam(
            &bck_post,
            &bck_post,
            &Reparam::posterior(1, cfg.bck_size, sample_seed(sd, 3)),
        ),
        (true, None) => bck_post[..cfg.bck_size].to_vec(),
    };
    // Decoder.
    let mut z = vec![0.0; ko * slot];
    for kk in 0..ko {
        z[kk * slot..kk * slot + int].copy_from_slice(&s_int[kk * int..(kk + 1) * int]);
        z[kk * slot + int..(kk + 1) * slot].copy_from_slice(&s_ext_mu[kk * ext..(kk + 1) * ext]);
    }
    let zp = r::linear(
        &z,
        w.get(&format!("{DEC}.slot_proj.weight")),
        Some(w.get(&format!("{DEC}.slot_proj.bias"))),
        f,
        Act::None,
    );
    // Position term of slot kk at patch p: the learned table, or W_rel (g_p − μ_kk) with
    // μ_kk the centre of the slot's last attention (weights normalised over patches).
    let pos_of: Box<dyn Fn(usize, usize, usize) -> f64> = if cfg.rel_pos {
        let wr = w.get(&format!("{DEC}.rel_pos.weight"));
        let pg = position_grid(grid);
        let mut mu = vec![0.0f64; ko * 4];
        for kk in 0..ko {
            let col = kk + 1;
            let z: f64 = (0..n).map(|p| attn[p * k + col] as f64 + 1e-8).sum();
            for j in 0..4 {
                mu[kk * 4 + j] = (0..n)
                    .map(|p| (attn[p * k + col] as f64 + 1e-8) / z * pg[j * n + p] as f64)
                    .sum();
            }
        }
        Box::new(move |kk, p, t| {
            (0..4)
                .map(|j| wr[t * 4 + j] as f64 * (pg[j * n + p] as f64 - mu[kk * 4 + j]))
                .sum()
        })
    } else {
        let pos = w.get(&format!("{DEC}.pos_embed"));
        Box::new(move |_, p, t| pos[p * f + t] as f64)
    };
    let mut hcur = vec![0.0; ko * n * f];
    for kk in 0..ko {
        for p in 0..n {
            for t in 0..f {
                hcur[(kk * n + p) * f + t] = (zp[kk * f + t] as f64 + pos_of(kk, p, t)) as f32;
            }
        }
    }
    let layers = cfg.decoder_hidden.len() + 1;
    for i in 0..layers {
        let name = format!("{DEC}.decoder_obj.{}", 2 * i);
        let out = w.tensors[&format!("{name}.weight")].shape[0];
        let act = if i + 1 < layers { Act::Relu } else { Act::None };
        hcur = r::linear(
            &hcur,
            w.get(&format!("{name}.weight")),
            Some(w.get(&format!("{name}.bias"))),
            out,
            act,
        );
    }
    let out_obj = hcur;
    let out_bck = match bck {
        true => mlp2(w, &format!("{DEC}.decoder_bck"), &s_bck),
        false => (0..n * (f + 1))
            .map(|i| match i % (f + 1) == f {
                true => crate::gold::NO_BACKGROUND_ALPHA,
                false => 0.0,
            })
            .collect(),
    };
    let mut masks = vec![0.0; k * n];
    let mut recon = vec![0.0; n * f];
    for p in 0..n {
        let feat_of = |kk: usize| -> &[f32] {
            if kk == 0 {
                &out_bck[p * (f + 1)..(p + 1) * (f + 1)]
            } else {
                let b = ((kk - 1) * n + p) * (f + 1);
                &out_obj[b..b + f + 1]
            }
        };
        let al: Vec<f64> = (0..k).map(|kk| feat_of(kk)[f] as f64).collect();
        let mx = al.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = al.iter().map(|a| (a - mx).exp()).sum();
        for kk in 0..k {
            masks[kk * n + p] = ((al[kk] - mx).exp() / z) as f32;
        }
        for t in 0..f {
            let v: f64 = (0..k)
                .map(|kk| masks[kk * n + p] as f64 * feat_of(kk)[t] as f64)
                .sum();
            recon[p * f + t] = v as f32;
        }
    }
    let out = GoldOutputs {
        feat,
        attn,
        logits: gamma,
        codes,
        s_int,
        s_ext: s_ext_mu,
        s_bck,
        masks,
        recon,
        target,
        ext_post,
        bck_post,
        out_bck,
    };
    (
        out,
        SlotStates {
            init: init_state,
            pre_last,
        },
    )
}

/// 4×4 RGB patches of the image resized to 4·grid, [N][48], each value replaced by the
/// mean of its cell when the patch is cut into `cells`×`cells` cells.
pub(crate) fn patch_target(
    image: &[f32],
    h: usize,
    wd: usize,
    grid: usize,
    cells: usize,
) -> Vec<f32> {
    let n = grid * grid;
    let small = r::resize(image, 3, h, wd, 4 * grid, 4 * grid);
    let side = 4 / cells.clamp(1, 4);
    let mut target = vec![0.0; n * 48];
    for py in 0..grid {
        for px in 0..grid {
            let at = |ch: usize, dy: usize, dx: usize| {
                small[(ch * 4 * grid + py * 4 + dy) * 4 * grid + px * 4 + dx] as f64
            };
            for ch in 0..3 {
                for dy in 0..4 {
                    for dx in 0..4 {
                        let (y0, x0) = (dy / side * side, dx / side * side);
                        let mut sum = 0.0;
                        for y in y0..y0 + side {
                            for x in x0..x0 + side {
                                sum += at(ch, y, x);
                            }
                        }
                        target[(py * grid + px) * 48 + (ch * 4 + dy) * 4 + dx] =
                            (sum / (side * side) as f64) as f32;
                    }
                }
            }
        }
    }
    target
}

/// The CNN encoder on the image resized to S×S plus the projected position grid, [F][N].
fn cnn_features(w: &GoldWeights, image: &[f32], h: usize, wd: usize) -> Vec<f32> {
    let cfg = &w.config;
    let (s, f) = (cfg.image_size, cfg.feat);
    let grid = cfg.grid().unwrap_or(0);
    let n = grid * grid;
    let img = r::resize(image, 3, h, wd, s, s);
    // CNN.
    let (mut x, mut ch, mut side) = (img, 3usize, s);
    for (i, &(stride, pad)) in cfg.cnn_layers().iter().enumerate() {
        let base = if i < CNN_RELU {
            format!("{ENC}.cnn.{i}.m")
        } else {
            format!("{ENC}.cnn.{i}")
        };
        let wt = &w.tensors[&format!("{base}.weight")];
        let act = if i < CNN_RELU { Act::Relu } else { Act::None };
        let (y, oh, _) = r::conv2d(
            &x,
            (1, ch, side, side),
            &wt.data,
            Some(w.get(&format!("{base}.bias"))),
            wt.shape[0],
            5,
            stride,
            pad,
            act,
        );
        x = y;
        ch = wt.shape[0];
        side = oh;
    }
    let mut feat = x;
    if !cfg.uses_enc_pos() {
        return feat;
    }
    // Positional embedding: 1×1 conv of the (x, y, 1−x, 1−y) grid.
    let pe = position_grid(grid);
    let pw = w.get(&format!("{ENC}.pos.projection.weight"));
    let pb = w.get(&format!("{ENC}.pos.projection.bias"));
    for o in 0..f {
        for p in 0..n {
            let v: f64 = (0..4)
                .map(|j| pw[o * 4 + j] as f64 * pe[j * n + p] as f64)
                .sum::<f64>()
                + pb[o] as f64;
            feat[o * n + p] = (feat[o * n + p] as f64 + v) as f32;
        }
    }
    feat
}

/// The training loss of SPEC §5 for one image, from [`forward_with`] (f64 sums of the f32
/// outputs), term by term.
pub fn train_loss(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    seed: Option<u32>,
    lw: &crate::gold::train::LossWeights,
) -> crate::gold::train::LossBreakdown {
    train_loss_init(w, image, h, wd, seed, None, lw)
}

/// [`train_loss`] with the initial slots drawn from `init` (see [`forward_features`]).
pub fn train_loss_init(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    seed: Option<u32>,
    init: Option<u32>,
    lw: &crate::gold::train::LossWeights,
) -> crate::gold::train::LossBreakdown {
    train_loss_target(w, image, h, wd, None, seed, init, lw)
}

/// [`train_loss_init`] with the target given ([N][F], backbone `cached`: the view's cached
/// features), None for the `patch` target.
#[allow(clippy::too_many_arguments)]
pub fn train_loss_target(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    target: Option<&[f32]>,
    seed: Option<u32>,
    init: Option<u32>,
    lw: &crate::gold::train::LossWeights,
) -> crate::gold::train::LossBreakdown {
    loss_of(
        w,
        &forward_features(w, image, h, wd, target, seed, init),
        lw,
    )
}

/// [`train_loss_target`] of the bi-level surrogate at θ = `w` around θ₀ = `frozen` (see
/// `GoldConfig::bilevel`): its finite differences at θ₀ are the bi-level gradient.
#[allow(clippy::too_many_arguments)]
pub fn train_loss_bilevel(
    w: &GoldWeights,
    frozen: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    target: Option<&[f32]>,
    seed: Option<u32>,
    init: Option<u32>,
    lw: &crate::gold::train::LossWeights,
) -> crate::gold::train::LossBreakdown {
    let (o, _) = forward_core(w, image, h, wd, target, seed, init, Some(frozen));
    loss_of(w, &o, lw)
}

fn loss_of(
    w: &GoldWeights,
    o: &GoldOutputs,
    lw: &crate::gold::train::LossWeights,
) -> crate::gold::train::LossBreakdown {
    let f = w.config.feat;
    let sq = |a: f32, b: f32| (a as f64 - b as f64).powi(2);
    let rec: f64 = o.recon.iter().zip(&o.target).map(|(&a, &b)| sq(a, b)).sum();
    // No background decoder, no term (see `LossParts::read`).
    let reg: f64 = match w.config.background {
        true => o
            .target
            .iter()
            .enumerate()
            .map(|(i, &t)| sq(o.out_bck[(i / f) * (f + 1) + i % f], t))
            .sum(),
        false => 0.0,
    };
    let gauss = |post: &[f32], d: usize| -> f64 {
        post.chunks(2 * d)
            .map(|row| {
                (0..d)
                    .map(|j| {
                        let (mu, lv) = (row[j] as f64, row[d + j] as f64);
                        0.5 * (mu * mu + lv.exp() - 1.0 - lv)
                    })
                    .sum::<f64>()
            })
            .sum()
    };
    let c = w.config.num_cls;
    let kl_gamma: f64 = o
        .logits
        .chunks(c)
        .map(|row| {
            let mx = row.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
            let z: f64 = row.iter().map(|&v| (v as f64 - mx).exp()).sum();
            (c as f64).ln()
                + row
                    .iter()
                    .map(|&v| {
                        let lp = v as f64 - mx - z.ln();
                        lp.exp() * lp
                    })
                    .sum::<f64>()
        })
        .sum();
    crate::gold::train::LossBreakdown::new(
        rec,
        [
            gauss(&o.ext_post, w.config.ext_size),
            gauss(&o.bck_post, w.config.bck_size),
            kl_gamma,
        ],
        reg,
        lw,
    )
}

/// ViT forward of an image [3][H][W] (RGB in [0, 1]): the tokens after block `out_layer`
/// through the final LayerNorm, CLS dropped, [N][D]. Normalisation, LayerScale and the
/// position table's bicubic resize are applied as written in the model, not folded.
pub fn vit_forward(
    w: &crate::gold::vit::VitWeights,
    image: &[f32],
    h: usize,
    wd: usize,
) -> Vec<f32> {
    let cfg = &w.config;
    let (s, d, p) = (cfg.image_size, cfg.hidden, cfg.patch);
    let (grid, t) = (cfg.grid(), cfg.tokens());
    let n = grid * grid;
    let (mean, std) = cfg.normalisation();
    let x: Vec<f32> = r::resize(image, 3, h, wd, s, s)
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let c = i / (s * s);
            ((v as f64 - mean[c] as f64) / std[c] as f64) as f32
        })
        .collect();
    let (emb, _, _) = r::conv2d(
        &x,
        (1, 3, s, s),
        w.get("embeddings.patch_embeddings.projection.weight"),
        Some(w.get("embeddings.patch_embeddings.projection.bias")),
        d,
        p,
        p,
        0,
        Act::None,
    );
    let pos = vit_positions(cfg, w.get("embeddings.position_embeddings"));
    let cls = w.get("embeddings.cls_token");
    let mut xs = vec![0.0f32; t * d];
    for c in 0..d {
        xs[c] = cls[c] + pos[c];
        for q in 0..n {
            xs[(q + 1) * d + c] = emb[c * n + q] + pos[(q + 1) * d + c];
        }
    }
    let lnf = |name: &str, x: &[f32]| {
        r::layer_norm(
            x,
            d,
            Some((
                w.get(&format!("{name}.weight")),
                w.get(&format!("{name}.bias")),
            )),
            cfg.ln_eps,
        )
        .0
    };
    let lin = |name: &str, x: &[f32], out: usize, a: Act| {
        r::linear(
            x,
            w.get(&format!("{name}.weight")),
            Some(w.get(&format!("{name}.bias"))),
            out,
            a,
        )
    };
    // x + λ ⊙ branch (λ = 1 without LayerScale).
    let residual = |x: &[f32], b: &[f32], scale: &Option<String>| -> Vec<f32> {
        let lam = scale.as_deref().map(|n| w.get(n));
        x.iter()
            .zip(b)
            .enumerate()
            .map(|(i, (a, b))| {
                let l = lam.map_or(1.0, |l| l[i % d] as f64);
                (*a as f64 + l * *b as f64) as f32
            })
            .collect()
    };
    for i in 0..cfg.used_layers() {
        let l = format!("encoder.layer.{i}");
        let names = cfg.layer_names(i);
        let h1 = lnf(&names.ln1, &xs);
        let q = lin(&format!("{l}.attention.attention.query"), &h1, d, Act::None);
        let k = lin(&format!("{l}.attention.attention.key"), &h1, d, Act::None);
        let v = lin(&format!("{l}.attention.attention.value"), &h1, d, Act::None);
        let att = r::attention(&q, &k, &v, t, cfg.heads);
        let o = lin(&format!("{l}.attention.output.dense"), &att, d, Act::None);
        let x1 = residual(&xs, &o, &names.scale1);
        let h2 = lnf(&names.ln2, &x1);
        let m = lin(&names.fc1, &h2, cfg.mlp, Act::Gelu);
        let m2 = lin(&names.fc2, &m, d, Act::None);
        xs = residual(&x1, &m2, &names.scale2);
    }
    lnf("layernorm", &xs)[d..].to_vec()
}

/// The position table for the input's grid: DINOv2's stored table resized by separable
/// bicubic interpolation (Keys kernel a = −0.75, half-pixel centres, taps outside the
/// table clamped to its edge), written out per output sample.
fn vit_positions(cfg: &crate::gold::vit::VitConfig, table: &[f32]) -> Vec<f32> {
    let (d, src, dst) = (cfg.hidden, cfg.table_grid(), cfg.grid());
    if src == dst {
        return table.to_vec();
    }
    let keys = |x: f64| -> f64 {
        let a = -0.75;
        let x = x.abs();
        if x < 1.0 {
            (a + 2.0) * x.powi(3) - (a + 3.0) * x.powi(2) + 1.0
        } else if x < 2.0 {
            a * x.powi(3) - 5.0 * a * x.powi(2) + 8.0 * a * x - 4.0 * a
        } else {
            0.0
        }
    };
    let scale = (dst as f32 / src as f32) as f64;
    // Weight of source sample j for output sample o.
    let weight = |o: usize, j: usize| -> f64 {
        let x = (o as f64 + 0.5) / scale - 0.5;
        let base = x.floor() as i64;
        (base - 1..=base + 2)
            .filter(|&i| i.clamp(0, src as i64 - 1) as usize == j)
            .map(|i| keys(x - i as f64))
            .sum()
    };
    let mut out = table[..d].to_vec();
    for oy in 0..dst {
        for ox in 0..dst {
            for c in 0..d {
                let mut acc = 0.0f64;
                for iy in 0..src {
                    let wy = weight(oy, iy);
                    if wy == 0.0 {
                        continue;
                    }
                    for ix in 0..src {
                        acc += wy * weight(ox, ix) * table[(1 + iy * src + ix) * d + c] as f64;
                    }
                }
                out.push(acc as f32);
            }
        }
    }
    out
}
