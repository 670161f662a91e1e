//! The analytic reference of the GOLD training gradient: the training loss of
//! [`super::gold::train_loss_target`] (SPEC §5), written again on the f64 [`Tape`], whose
//! reverse pass gives the exact gradient of every parameter tensor. The device backward is
//! checked against it (tests/gold_bwd.rs); the tape is checked against its own finite
//! differences, between forwards on one smooth piece (equal ReLU sign patterns).
//!
//! It follows [`super::gold`]'s forward op by op (same noise draws, same ε, same order of
//! slots), but every value stays in f64.

use std::collections::BTreeMap;

use super::tape::{Tape, Unary, V, ZERO};
use crate::gold::train::{gumbel_seed, sample_seed, LossBreakdown, LossWeights};
use crate::gold::{position_grid, GoldWeights, CNN_RELU, DEC, ENC, NO_BACKGROUND_ALPHA};
use crate::nn::backward::Reparam;
use crate::nn::random::{gumbel, normal};

/// The loss and the gradient of its total with respect to every weight tensor (official
/// names and layouts).
pub struct GoldGradient {
    pub loss: LossBreakdown,
    pub grads: BTreeMap<String, Vec<f64>>,
    /// ReLU input signs of the forward ([`Tape::relu_signs`]).
    pub relu_signs: Vec<bool>,
}

/// The gradient of [`super::gold::train_loss_target`] (or, with `bilevel`, of
/// [`super::gold::train_loss_bilevel`] around the same weights).
#[allow(clippy::too_many_arguments)]
pub fn train_gradient(
    w: &GoldWeights,
    image: &[f32],
    h: usize,
    wd: usize,
    target: Option<&[f32]>,
    seed: Option<u32>,
    init: Option<u32>,
    lw: &LossWeights,
) -> GoldGradient {
    let shift = match w.config.bilevel && w.config.num_iterations > 1 {
        true => {
            let mut f0 = Fwd::new(w);
            Some(f0.run(image, h, wd, target, seed, init, None, lw).2)
        }
        false => None,
    };
    let mut f = Fwd::new(w);
    let (loss, total, _) = f.run(image, h, wd, target, seed, init, shift.as_ref(), lw);
    let g = f.t.grad(total);
    let grads =
        f.p.iter()
            .map(|(name, v)| {
                let gv = &g[v.0];
                let n = f.t.len(*v);
                (
                    name.clone(),
                    if gv.is_empty() {
                        vec![0.0; n]
                    } else {
                        gv.clone()
                    },
                )
            })
            .collect();
    GoldGradient {
        loss,
        grads,
        relu_signs: f.t.relu_signs().to_vec(),
    }
}

/// The slot states (s_ext, logits) at the start and entering the last iteration.
struct States {
    init: (Vec<f64>, Vec<f64>),
    pre_last: (Vec<f64>, Vec<f64>),
}

struct Fwd<'a> {
    w: &'a GoldWeights,
    t: Tape,
    p: BTreeMap<String, V>,
}

impl<'a> Fwd<'a> {
    fn new(w: &'a GoldWeights) -> Self {
        let mut t = Tape::new();
        let p = w
            .tensors
            .iter()
            .map(|(name, ht)| (name.clone(), t.leaf_f32(&ht.data)))
            .collect();
        Fwd { w, t, p }
    }

    fn p(&self, name: &str) -> V {
        *self
            .p
            .get(name)
            .unwrap_or_else(|| panic!("GOLD weights have no `{name}`"))
    }

    fn shape(&self, name: &str) -> &[usize] {
        &self.w.tensors[name].shape
    }

    fn konst(&mut self, v: Vec<f64>) -> V {
        self.t.leaf(v)
    }

    /// x [rows][in] Wᵀ (+ b) for W [out][in].
    fn linear(&mut self, x: V, wname: &str, bname: Option<&str>) -> V {
        let (out, inp) = {
            let s = self.shape(wname);
            (s[0], s[1..].iter().product::<usize>())
        };
        let rows = self.t.len(x) / inp;
        let wv = self.p(wname);
        let y = self.t.matmul(x, wv, rows, inp, out, false, true);
        match bname {
            Some(b) => {
                let bv = self.p(b);
                let bb = self
                    .t
                    .gather(bv, (0..rows * out).map(|i| i % out).collect());
                self.t.add(y, bb)
            }
            None => y,
        }
    }

    fn mlp2(&mut self, name: &str, x: V) -> V {
        let h = self.linear(
            x,
            &format!("{name}.0.weight"),
            Some(&format!("{name}.0.bias")),
        );
        let h = self.t.unary(h, Unary::Relu);
        self.linear(
            h,
            &format!("{name}.2.weight"),
            Some(&format!("{name}.2.bias")),
        )
    }

    fn ln(&mut self, name: &str, x: V, cols: usize) -> V {
        let gb = (
            self.p(&format!("{name}.weight")),
            self.p(&format!("{name}.bias")),
        );
        let eps = self.w.config.ln_eps as f64;
        self.t.layer_norm(x, Some(gb), cols, eps)
    }

    /// Columns `start..start + len` of x [rows][width].
    fn cols(&mut self, x: V, width: usize, start: usize, len: usize) -> V {
        let rows = self.t.len(x) / width;
        let idx = (0..rows * len)
            .map(|i| (i / len) * width + start + i % len)
            .collect();
        self.t.gather(x, idx)
    }

    /// Rows `start..start + len` of x [..][width].
    fn rows(&mut self, x: V, width: usize, start: usize, len: usize) -> V {
        self.t
            .gather(x, (start * width..(start + len) * width).collect())
    }

    fn transpose(&mut self, x: V, r: usize, c: usize) -> V {
        self.t
            .gather(x, (0..r * c).map(|i| (i % r) * c + i / r).collect())
    }

    /// The reparameterised sample of `nn_reparam` (see [`Reparam`]).
    fn reparam(&mut self, mu: V, ls: V, p: &Reparam) -> V {
        let at = |off: usize| -> Vec<usize> {
            (0..p.rows * p.d)
                .map(|i| (i / p.d) * p.row_stride + i % p.d + off)
                .collect()
        };
        let m = self.t.gather(mu, at(p.mu_off));
        let l = self.t.gather(ls, at(p.ls_off));
        let l = self.t.affine(l, p.a as f64, 0.0);
        let e = self.t.unary(l, Unary::Exp);
        let eps = self.konst(
            (0..p.rows * p.d)
                .map(|i| normal(p.seed, i as u32))
                .collect(),
        );
        let n = self.t.mul(e, eps);
        self.t.add(m, n)
    }

    /// Rows of softmax((x + Gumbel noise of `seed`) / τ).
    fn pi(&mut self, x: V, cols: usize, tau: f32, seed: Option<u32>) -> V {
        let x = match seed {
            Some(s) => {
                let n = self.t.len(x);
                let g = self.konst((0..n).map(|i| gumbel(s, i as u32)).collect());
                self.t.add(x, g)
            }
            None => x,
        };
        self.t.softmax(x, cols, tau as f64)
    }

    /// One PyTorch GRUCell step for rows of x [rows][in], h [rows][H].
    fn gru(&mut self, name: &str, x: V, hs: V, hid: usize) -> V {
        let gi = self.linear(
            x,
            &format!("{name}.weight_ih"),
            Some(&format!("{name}.bias_ih")),
        );
        let gh = self.linear(
            hs,
            &format!("{name}.weight_hh"),
            Some(&format!("{name}.bias_hh")),
        );
        let part = |f: &mut Self, v: V, i: usize| f.cols(v, 3 * hid, i * hid, hid);
        let (ir, iz, inn) = (part(self, gi, 0), part(self, gi, 1), part(self, gi, 2));
        let (hr, hz, hn) = (part(self, gh, 0), part(self, gh, 1), part(self, gh, 2));
        let r = self.t.add(ir, hr);
        let r = self.t.unary(r, Unary::Sigmoid);
        let z = self.t.add(iz, hz);
        let z = self.t.unary(z, Unary::Sigmoid);
        let rh = self.t.mul(r, hn);
        let n = self.t.add(inn, rh);
        let n = self.t.unary(n, Unary::Tanh);
        // (1 − z) n + z h = n + z (h − n).
        let d = self.t.sub(hs, n);
        let zd = self.t.mul(z, d);
        self.t.add(n, zd)
    }

    fn sq_sum(&mut self, a: V, b: V) -> V {
        let d = self.t.sub(a, b);
        let s = self.t.unary(d, Unary::Square);
        self.t.sum(s)
    }

    /// Σ over rows of (μ, log σ²) of KL(N(μ, σ²) ‖ N(0, 1)).
    fn gauss_kl(&mut self, post: V, d: usize) -> V {
        let mu = self.cols(post, 2 * d, 0, d);
        let lv = self.cols(post, 2 * d, d, d);
        let m2 = self.t.unary(mu, Unary::Square);
        let e = self.t.unary(lv, Unary::Exp);
        let a = self.t.add(m2, e);
        let a = self.t.sub(a, lv);
        let a = self.t.affine(a, 0.5, -0.5);
        self.t.sum(a)
    }

    /// The CNN encoder on the resized image plus the projected position grid, [F][N].
    fn cnn(&mut self, image: &[f32], h: usize, wd: usize) -> V {
        let cfg = self.w.config.clone();
        let (s, f) = (cfg.image_size, cfg.feat);
        let img = super::nn::resize(image, 3, h, wd, s, s);
        let mut x = self.t.leaf_f32(&img);
        let (mut ch, mut side) = (3usize, s);
        for (i, &(stride, pad)) in cfg.cnn_layers().iter().enumerate() {
            let base = match i < CNN_RELU {
                true => format!("{ENC}.cnn.{i}.m"),
                false => format!("{ENC}.cnn.{i}"),
            };
            let cout = self.shape(&format!("{base}.weight"))[0];
            let kk = 5;
            let oside = (side + 2 * pad - kk) / stride + 1;
            // im2col: [oside²][ch·25], (ci, dy, dx) fastest last, zero outside.
            let mut idx = Vec::with_capacity(oside * oside * ch * kk * kk);
            for oy in 0..oside {
                for ox in 0..oside {
                    for ci in 0..ch {
                        for dy in 0..kk {
                            for dx in 0..kk {
                                let iy = (oy * stride + dy) as isize - pad as isize;
                                let ix = (ox * stride + dx) as isize - pad as isize;
                                let inside = iy >= 0
                                    && ix >= 0
                                    && (iy as usize) < side
                                    && (ix as usize) < side;
                                idx.push(match inside {
                                    true => (ci * side + iy as usize) * side + ix as usize,
                                    false => ZERO,
                                });
                            }
                        }
                    }
                }
            }
            let cols = self.t.gather(x, idx);
            let wv = self.p(&format!("{base}.weight"));
            let np = oside * oside;
            let y = self.t.matmul(wv, cols, cout, ch * kk * kk, np, false, true);
            let b = self.p(&format!("{base}.bias"));
            let bb = self.t.gather(b, (0..cout * np).map(|i| i / np).collect());
            let y = self.t.add(y, bb);
            x = match i < CNN_RELU {
                true => self.t.unary(y, Unary::Relu),
                false => y,
            };
            ch = cout;
            side = oside;
        }
        if !cfg.uses_enc_pos() {
            return x;
        }
        let n = side * side;
        let pe = self.t.leaf_f32(&position_grid(side));
        let pw = self.p(&format!("{ENC}.pos.projection.weight"));
        let pos = self.t.matmul(pw, pe, f, 4, n, false, false);
        let pb = self.p(&format!("{ENC}.pos.projection.bias"));
        let bb = self.t.gather(pb, (0..f * n).map(|i| i / n).collect());
        let pos = self.t.add(pos, bb);
        self.t.add(x, pos)
    }

    /// The forward and loss: the terms, the total on the tape and the slot states;
    /// `shift`: the bi-level surrogate's states at θ₀.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &mut self,
        image: &[f32],
        h: usize,
        wd: usize,
        target: Option<&[f32]>,
        seed: Option<u32>,
        init: Option<u32>,
        shift: Option<&States>,
        lw: &LossWeights,
    ) -> (LossBreakdown, V, States) {
        let cfg = self.w.config.clone();
        let gseed = |step: usize| seed.map(|s| gumbel_seed(s, step));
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
        let ko = k - 1;
        let tgt = match target {
            Some(fs) => fs.to_vec(),
            None => super::gold::patch_target(image, h, wd, grid, cfg.target_cells),
        };
        let tgt = self.t.leaf_f32(&tgt);
        let feat = match target {
            Some(fs) if !cfg.uses_cnn() => {
                let x = self.t.leaf_f32(fs);
                self.transpose(x, n, f)
            }
            _ => self.cnn(image, h, wd),
        };
        let bck = cfg.background;
        let s_bck_raw = bck.then(|| self.mlp2(&format!("{ENC}.enc_bck"), feat));
        let tokens = self.transpose(feat, f, n);
        let l0 = self.ln(&format!("{ENC}.layer_norm"), tokens, f);
        let emb = self.mlp2(&format!("{ENC}.mlp"), l0);
        let bck_q = match s_bck_raw {
            Some(raw) => self.linear(raw, &format!("{ENC}.bck_proj.weight"), None),
            None => self.konst(vec![0.0; slot]),
        };
        let sa = format!("{ENC}.savi");
        let inputs = self.ln(&format!("{sa}.norm_inputs"), emb, f);
        let kmat = self.linear(inputs, &format!("{sa}.project_k.weight"), None);
        let kmat = self.t.affine(kmat, 1.0 / (slot as f64).sqrt(), 0.0);
        let vmat = self.linear(inputs, &format!("{sa}.project_v.weight"), None);
        let protos = self.p(&format!("{ENC}.protos"));
        let pn = self.ln(&format!("{sa}.norm_protos"), protos, int);
        let protos_hat = self.linear(pn, &format!("{sa}.project_p.weight"), None);
        let sd0 = init.unwrap_or_else(|| crate::gold::init_seed(seed));
        let (em, es) = (
            self.p(&format!("{sa}.ext_mu")),
            self.p(&format!("{sa}.ext_log_sigma")),
        );
        let mut s_ext = self.reparam(em, es, &cfg.init_reparam(ext, sample_seed(sd0, 0)));
        let (im, is) = (
            self.p(&format!("{sa}.int_mu")),
            self.p(&format!("{sa}.int_log_sigma")),
        );
        let mut logits = self.reparam(im, is, &cfg.init_reparam(c, sample_seed(sd0, 1)));
        let init_state = (self.t.val(s_ext).to_vec(), self.t.val(logits).to_vec());
        let iterations = cfg.num_iterations;
        let first = match shift {
            Some(st0) => {
                // sg(s) + init(θ) − sg(init(θ₀)).
                let shifted = |f: &mut Self, now: V, s0: &[f64], i0: &[f64]| {
                    let d = f.konst(s0.iter().zip(i0).map(|(a, b)| a - b).collect());
                    f.t.add(now, d)
                };
                s_ext = shifted(self, s_ext, &st0.pre_last.0, &st0.init.0);
                logits = shifted(self, logits, &st0.pre_last.1, &st0.init.1);
                iterations - 1
            }
            None => 0,
        };
        let mut pre_last = (vec![], vec![]);
        let ph_t = self.transpose(protos_hat, c, int);
        let mut attn = None;
        for it in first..iterations {
            if it + 1 == iterations {
                pre_last = (self.t.val(s_ext).to_vec(), self.t.val(logits).to_vec());
            }
            let pi = self.pi(logits, c, cfg.tau, gseed(it));
            let s_int = self.t.matmul(pi, protos_hat, k, c, int, false, false);
            // Slot 0 is the background query, slots 1.. are [s_int, s_ext].
            let all = self.t.concat(&[bck_q, s_int, s_ext]);
            let idx = (0..k * slot)
                .map(|i| {
                    let (kk, j) = (i / slot, i % slot);
                    match (kk, j < int) {
                        (0, _) => j,
                        (_, true) => slot + kk * int + j,
                        (_, false) => slot + k * int + kk * ext + j - int,
                    }
                })
                .collect();
            let slots = self.t.gather(all, idx);
            let q = self.linear(slots, &format!("{sa}.project_q.weight"), None);
            let al = self.t.matmul(kmat, q, n, slot, k, false, true);
            let a = self.t.softmax(al, k, 1.0);
            let at = self.transpose(a, n, k);
            let wts = self.t.normalize(at, n, 1e-8);
            let upd = self.t.matmul(wts, vmat, k, n, slot, false, false);
            let u_int = self.cols(upd, slot, 0, int);
            let u_ext = self.cols(upd, slot, int, ext);
            let last = it + 1 == iterations;
            s_ext = self.gru(&format!("{sa}.gru_ext"), u_ext, s_ext, ext);
            if !last {
                let l = self.ln(&format!("{sa}.norm_mlp_ext"), s_ext, ext);
                let res = self.mlp2(&format!("{sa}.mlp_ext"), l);
                s_ext = self.t.add(s_ext, res);
            }
            let mut hst = self.gru(&format!("{sa}.gru_int"), u_int, s_int, int);
            if !last {
                let l = self.ln(&format!("{sa}.norm_mlp_int"), hst, int);
                let res = self.mlp2(&format!("{sa}.mlp_int"), l);
                hst = self.t.add(hst, res);
            }
            let lg = self.t.matmul(hst, ph_t, k, int, c, false, false);
            logits = self.t.affine(lg, 1.0 / (int as f64).sqrt(), 0.0);
            attn = Some(a);
        }
        let attn = attn.expect("at least one slot-attention iteration");
        let gamma = self.rows(logits, c, 1, ko);
        let pi = self.pi(gamma, c, cfg.tau, gseed(iterations));
        let s_int = self.t.matmul(pi, protos, ko, c, int, false, false);
        let s_ext_o = self.rows(s_ext, ext, 1, ko);
        let ext_post = self.mlp2(&format!("{ENC}.enc_ext"), s_ext_o);
        let s_ext_mu = match seed {
            Some(sd) => self.reparam(
                ext_post,
                ext_post,
                &Reparam::posterior(ko, ext, sample_seed(sd, 2)),
            ),
            None => self.cols(ext_post, 2 * ext, 0, ext),
        };
        let bck_post = s_bck_raw.map(|raw| self.mlp2(&format!("{ENC}.bck2lat"), raw));
        let s_bck = bck_post.map(|bp| match seed {
            Some(sd) => self.reparam(
                bp,
                bp,
                &Reparam::posterior(1, cfg.bck_size, sample_seed(sd, 3)),
            ),
            None => self.cols(bp, 2 * cfg.bck_size, 0, cfg.bck_size),
        });
        // Decoder.
        let zc = self.t.concat(&[s_int, s_ext_mu]);
        let z = self.t.gather(
            zc,
            (0..ko * slot)
                .map(|i| {
                    let (kk, j) = (i / slot, i % slot);
                    match j < int {
                        true => kk * int + j,
                        false => ko * int + kk * ext + j - int,
                    }
                })
                .collect(),
        );
        let zp = self.linear(
            z,
            &format!("{DEC}.slot_proj.weight"),
            Some(&format!("{DEC}.slot_proj.bias")),
        );
        let zb = self.t.gather(
            zp,
            (0..ko * n * f).map(|i| (i / (n * f)) * f + i % f).collect(),
        );
        let pos = if cfg.rel_pos {
            // W_rel (g_p − μ_k), μ_k the centre of slot k's last attention.
            let pg = position_grid(grid);
            let pg_t = self.t.leaf_f32(
                &(0..n * 4)
                    .map(|i| pg[(i % 4) * n + i / 4])
                    .collect::<Vec<f32>>(),
            );
            let at = self.transpose(attn, n, k);
            let at1 = self.rows(at, n, 1, ko);
            let wts = self.t.normalize(at1, n, 1e-8);
            let mu = self.t.matmul(wts, pg_t, ko, n, 4, false, false);
            let wr = self.p(&format!("{DEC}.rel_pos.weight"));
            let gp = self.t.matmul(pg_t, wr, n, 4, f, false, true);
            let mp = self.t.matmul(mu, wr, ko, 4, f, false, true);
            let gpb = self
                .t
                .gather(gp, (0..ko * n * f).map(|i| i % (n * f)).collect());
            let mpb = self.t.gather(
                mp,
                (0..ko * n * f).map(|i| (i / (n * f)) * f + i % f).collect(),
            );
            self.t.sub(gpb, mpb)
        } else {
            let pe = self.p(&format!("{DEC}.pos_embed"));
            self.t
                .gather(pe, (0..ko * n * f).map(|i| i % (n * f)).collect())
        };
        let mut hcur = self.t.add(zb, pos);
        let layers = cfg.decoder_hidden.len() + 1;
        for i in 0..layers {
            let name = format!("{DEC}.decoder_obj.{}", 2 * i);
            hcur = self.linear(
                hcur,
                &format!("{name}.weight"),
                Some(&format!("{name}.bias")),
            );
            if i + 1 < layers {
                hcur = self.t.unary(hcur, Unary::Relu);
            }
        }
        let out_obj = hcur;
        let out_bck = match s_bck {
            Some(sb) => self.mlp2(&format!("{DEC}.decoder_bck"), sb),
            None => self.konst(
                (0..n * (f + 1))
                    .map(|i| match i % (f + 1) == f {
                        true => NO_BACKGROUND_ALPHA as f64,
                        false => 0.0,
                    })
                    .collect(),
            ),
        };
        // Mixture over slots at each patch: slot 0 draws the background decoder's output.
        let dec = self.t.concat(&[out_bck, out_obj]);
        let at_of = |kk: usize, p: usize, t: usize| match kk {
            0 => p * (f + 1) + t,
            _ => n * (f + 1) + ((kk - 1) * n + p) * (f + 1) + t,
        };
        let alpha = self
            .t
            .gather(dec, (0..n * k).map(|i| at_of(i % k, i / k, f)).collect());
        let masks = self.t.softmax(alpha, k, 1.0);
        // recon[p][t] = Σ_k masks[p][k] · feat_k[p][t], summed over the fastest index k.
        let mb = self.t.gather(
            masks,
            (0..n * f * k).map(|i| (i / (f * k)) * k + i % k).collect(),
        );
        let fb = self.t.gather(
            dec,
            (0..n * f * k)
                .map(|i| at_of(i % k, i / (f * k), (i / k) % f))
                .collect(),
        );
        let prod = self.t.mul(mb, fb);
        let recon = self
            .t
            .seg_sum(prod, (0..n * f * k).map(|i| i / k).collect(), n * f);
        // Loss.
        let rec = self.sq_sum(recon, tgt);
        let reg = match bck {
            true => {
                let ob = self.t.gather(
                    out_bck,
                    (0..n * f).map(|i| (i / f) * (f + 1) + i % f).collect(),
                );
                Some(self.sq_sum(ob, tgt))
            }
            false => None,
        };
        let kl_ext = self.gauss_kl(ext_post, ext);
        let kl_bck = bck_post.map(|bp| self.gauss_kl(bp, cfg.bck_size));
        // KL(Cat(γ) ‖ uniform) = ln C + Σ p log p per slot.
        let lp = self.t.log_softmax(gamma, c);
        let pr = self.t.unary(lp, Unary::Exp);
        let plp = self.t.mul(pr, lp);
        let s = self.t.sum(plp);
        let kl_gamma = self.t.affine(s, 1.0, ko as f64 * (c as f64).ln());
        let (b_kld, b_reg) = (lw.beta_kld as f64, lw.beta_reg as f64);
        let mut total = rec;
        for kl in [Some(kl_ext), kl_bck, Some(kl_gamma)].into_iter().flatten() {
            let s = self.t.affine(kl, b_kld, 0.0);
            total = self.t.add(total, s);
        }
        if let Some(r) = reg {
            let s = self.t.affine(r, b_reg, 0.0);
            total = self.t.add(total, s);
        }
        let v = |f: &Self, x: Option<V>| x.map(|x| f.t.val(x)[0]).unwrap_or(0.0);
        let loss = LossBreakdown::new(
            v(self, Some(rec)),
            [
                v(self, Some(kl_ext)),
                v(self, kl_bck),
                v(self, Some(kl_gamma)),
            ],
            v(self, reg),
            lw,
        );
        (
            loss,
            total,
            States {
                init: init_state,
                pre_last,
            },
        )
    }
}
