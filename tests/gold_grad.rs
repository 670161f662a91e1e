//! The GOLD backward against the analytic reference: the training loss written again on an
//! f64 reverse-mode tape (`reference::gold_grad`), whose reverse pass is the exact gradient.
//! For every configuration the CI checks, over [`SEEDS`] seeds (each draws the weights, the
//! image or features and the noise; none was picked), in the sampled and the deterministic
//! mode, every parameter tensor of the device gradient is within [`GRAD_REL`] of the tape's.
//! The tape itself is checked against central differences of its own f64 loss, only between
//! forwards with the same ReLU sign pattern: on one smooth piece, where differences are
//! valid. The finite-difference tests of tests/gold_bwd.rs stay for what they add: the
//! device against an independent f32 forward (`reference::gold`).

use std::collections::BTreeMap;

use rand::Rng;
use sago_engine::gold::train::{download_params, GoldTrainable, LossWeights, Param};
use sago_engine::gold::{Backbone, GoldConfig, GoldWeights, HostTensor, SlotInput};
use sago_engine::nn::Graph;
use sago_engine::reference::gold as rg;
use sago_engine::reference::gold_grad::{train_gradient, GoldGradient};
use sago_engine::Context;
use sago_tests::{context, finish, gold_train_config, random_gold_weights, rng};

/// Seeds per configuration and mode.
const SEEDS: u64 = 10;
/// ‖g_device − g_tape‖₂ / ‖g_tape‖₂ per parameter tensor. The device runs in f32 (~40
/// layers each within ~1e-6 relative). Measured over the eleven configurations (1 300 to
/// 1 580 comparisons each): medians 2.4e-7 to 7.6e-7, worst 3.7e-4 (training size,
/// `int_log_sigma`, against the floor), 3.5e-4 without a floor (no background,
/// `project_k.weight`); the others' worst 5e-6 to 5e-5.
const GRAD_REL: f64 = 1e-3;
/// A tensor whose tape gradient norm is below this fraction of the model's largest is
/// compared against that fraction instead: such a gradient is the small difference of
/// large flows (a saturated softmax: π within ~1e-5 of one-hot scales the gradient of its
/// logits by that and leaves the f32 rounding of the flows, ~6e-8 of them, in place). At
/// the training size, sampled, `int_mu` and `int_log_sigma` (norms ~3e-7 of the largest)
/// differ by 1.2e-5 absolute, 1.1e-8 of the largest norm; 3e-5 puts them at 4e-4.
const GRAD_FLOOR: f64 = 3e-5;
/// Device loss against the tape's, relative (as `LOSS_TOL` of tests/gold_bwd.rs: the f32
/// forward's rounding; worst measured there 1.1e-7).
const LOSS_TOL: f64 = 3e-7;
/// The f32 reference loss against the tape's f64 one, relative: the same rounding on the
/// reference's side.
const REF_LOSS_TOL: f64 = 3e-7;
/// Step of the tape's own central differences, × max(1, |θ|).
const FD_STEP: f64 = 1e-4;
/// The tape against its own central differences, relative to max(|g|, 1e-3 · max |g| of
/// the model): truncation ~h² f''' / 6 and cancellation ~1e-16 · |L| / h on losses of
/// ~10³ (at h = 1e-6 the cancellation alone reached 1.7e-5). Measured at 1e-4: worst
/// 4.1e-7 over 864 coordinates, none at a kink; ×25.
const TAPE_FD_TOL: f64 = 1e-5;

fn feature_input(base: GoldConfig) -> GoldConfig {
    GoldConfig {
        backbone: Backbone::Cached,
        slot_input: SlotInput::Features,
        feature_grid: 5,
        feat: 13,
        rel_pos: true,
        ..base
    }
}

/// One draw of a configuration: weights, image, target (backbone `cached`).
struct Case {
    w: GoldWeights,
    image: Vec<f32>,
    size: (usize, usize),
    target: Option<Vec<f32>>,
}

fn case(cfg: &GoldConfig, seed: u64, size: (usize, usize)) -> Case {
    let w = random_gold_weights(cfg, 1000 + seed);
    let mut r = rng(2000 + seed);
    let image = (0..3 * size.0 * size.1)
        .map(|_| r.gen_range(0.0f32..1.0))
        .collect();
    let target = (cfg.backbone == Backbone::Cached).then(|| {
        let n = cfg.patches().unwrap() * cfg.feat;
        (0..n).map(|_| r.gen_range(0.0f32..1.0)).collect()
    });
    Case {
        w,
        image,
        size,
        target,
    }
}

/// The device loss and gradient (official names) of one image.
fn device_gradient(
    ctx: &Context,
    c: &Case,
    seed: Option<u32>,
    init: Option<u32>,
    lw: &LossWeights,
) -> (f64, BTreeMap<String, HostTensor>) {
    let cfg = &c.w.config;
    let (h, wd) = c.size;
    let model = GoldTrainable::upload(ctx, &c.w).unwrap();
    let grads = model.grads(ctx).unwrap();
    let mut g = Graph::new(ctx).unwrap();
    grads.zero(&mut g.rec);
    let img = g.input("test.image", &[1, 3, h, wd], &c.image).unwrap();
    let tt = c.target.as_ref().map(|t| {
        g.input("test.target", &[t.len() / cfg.feat, cfg.feat], t)
            .unwrap()
    });
    let acts = model
        .forward_target(&mut g, &img, tt.as_ref(), cfg.tau, seed, init)
        .unwrap();
    let parts = model.backward(&mut g, &acts, &grads, lw, 1.0).unwrap();
    let prog = ctx.build(&g.rec).unwrap();
    ctx.run(&prog).unwrap();
    let loss = parts.read(ctx, &acts, lw).unwrap().total;
    // The gradients by the parameters' row blocks, reassembled like the weights.
    let as_params: Vec<Param> = model
        .params()
        .unwrap()
        .into_iter()
        .map(|p| Param {
            tensor: grads.by_name[&p.tensor.name].clone(),
            ..p
        })
        .collect();
    let out = download_params(ctx, &as_params).unwrap();
    drop((prog, g, img, tt, acts, parts, grads, model));
    (loss, out)
}

fn tape_gradient(c: &Case, seed: Option<u32>, init: Option<u32>, lw: &LossWeights) -> GoldGradient {
    let (h, wd) = c.size;
    train_gradient(&c.w, &c.image, h, wd, c.target.as_deref(), seed, init, lw)
}

fn norm(v: impl Iterator<Item = f64>) -> f64 {
    v.map(|x| x * x).sum::<f64>().sqrt()
}

/// The device against the tape over [`SEEDS`] draws, both modes; returns the worst
/// per-tensor relative error.
fn check(cfg: &GoldConfig, size: (usize, usize), init: Option<u32>) -> f64 {
    let ctx = context();
    let lw = LossWeights::default();
    let mut worst = (0.0f64, String::new());
    let mut all = vec![];
    let mut floored = 0;
    for s in 0..SEEDS {
        let c = case(cfg, s, size);
        for mode in [Some(7 + s as u32), None] {
            let tape = tape_gradient(&c, mode, init, &lw);
            let (h, wd) = size;
            let want = tape.loss.total;
            if !cfg.bilevel {
                let r = rg::train_loss_target(
                    &c.w,
                    &c.image,
                    h,
                    wd,
                    c.target.as_deref(),
                    mode,
                    init,
                    &lw,
                );
                let e = (r.total - want).abs() / want.abs().max(1.0);
                assert!(
                    e <= REF_LOSS_TOL,
                    "seed {s} {mode:?}: reference loss {} tape {want} ({e:.2e})",
                    r.total
                );
            }
            let (got, dev) = device_gradient(&ctx, &c, mode, init, &lw);
            let le = (got - want).abs() / want.abs().max(1.0);
            assert!(
                le <= LOSS_TOL,
                "seed {s} {mode:?}: device loss {got}, tape {want} ({le:.2e})"
            );
            let scale = dev
                .keys()
                .map(|n| norm(tape.grads[n].iter().copied()))
                .fold(0.0, f64::max);
            for (name, d) in &dev {
                let t = &tape.grads[name];
                let tn = norm(t.iter().copied());
                let diff = norm(d.data.iter().zip(t).map(|(&a, &b)| a as f64 - b));
                let e = diff / tn.max(GRAD_FLOOR * scale);
                all.push(e);
                floored += (tn < GRAD_FLOOR * scale) as usize;
                if e > worst.0 {
                    worst = (e, format!("seed {s} {mode:?} `{name}` (‖g‖ {tn:.3e})"));
                }
            }
        }
    }
    all.sort_by(|a, b| a.total_cmp(b));
    eprintln!(
        "{} tensor comparisons ({floored} against the floor): median {:.2e}, 99th {:.2e}, worst {:.2e} at {}",
        all.len(),
        all[all.len() / 2],
        all[all.len() * 99 / 100],
        worst.0,
        worst.1
    );
    assert!(worst.0 <= GRAD_REL, "worst {:.2e} at {}", worst.0, worst.1);
    finish(ctx);
    worst.0
}

#[test]
fn device_gradient_matches_the_analytic_reference() {
    check(&gold_train_config(), (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_with_relative_positions() {
    check(
        &GoldConfig {
            rel_pos: true,
            ..gold_train_config()
        },
        (36, 40),
        None,
    );
}

#[test]
fn device_gradient_matches_the_analytic_reference_with_one_downsampling() {
    let cfg = GoldConfig {
        rel_pos: true,
        image_size: 20,
        cnn_strides: vec![2, 1, 1, 1, 1, 1],
        ..gold_train_config()
    };
    check(&cfg, (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_with_a_cached_target() {
    let cfg = GoldConfig {
        backbone: Backbone::Cached,
        feat: 13,
        rel_pos: true,
        ..gold_train_config()
    };
    check(&cfg, (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_with_feature_input() {
    check(&feature_input(gold_train_config()), (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_without_background() {
    let cfg = GoldConfig {
        rel_pos: true,
        background: false,
        ..gold_train_config()
    };
    check(&cfg, (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_with_the_mean_colour_target() {
    let cfg = GoldConfig {
        rel_pos: true,
        target_cells: 1,
        ..gold_train_config()
    };
    check(&cfg, (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_without_encoder_positions() {
    let cfg = GoldConfig {
        rel_pos: true,
        enc_pos: false,
        ..gold_train_config()
    };
    check(&cfg, (36, 40), None);
}

#[test]
fn device_gradient_matches_the_analytic_reference_with_learned_slots_and_fresh_draws() {
    let cfg = feature_input(GoldConfig {
        learned_slots: true,
        ..gold_train_config()
    });
    check(&cfg, (36, 40), None);
    check(&cfg, (36, 40), Some(0x1234_5678));
}

#[test]
fn device_gradient_matches_the_analytic_reference_bilevel() {
    let cfg = feature_input(GoldConfig {
        learned_slots: true,
        bilevel: true,
        num_iterations: 3,
        ..gold_train_config()
    });
    check(&cfg, (36, 40), None);
}

/// Every reduction spans more than one workgroup here (see tests/gold_bwd.rs).
#[test]
fn device_gradient_matches_the_analytic_reference_at_training_size() {
    let cfg = GoldConfig {
        image_size: 48,
        num_slots: 4,
        num_cls: 11,
        int_size: 32,
        ext_size: 6,
        bck_size: 8,
        mlp_hidden: 65,
        cnn_hidden: 16,
        feat: 48,
        decoder_hidden: vec![129, 72],
        num_iterations: 2,
        ..GoldConfig::default()
    };
    check(&cfg, (64, 64), None);
}

/// The bundled model's configuration (tools/models/gold_features384_block8.json: frozen
/// 384-wide features on a 16×16 grid as the slot input, eight slots, three iterations, no
/// background slot, τ = 0.1).
#[test]
fn device_gradient_matches_the_analytic_reference_at_the_bundled_configuration() {
    let cfg = GoldConfig {
        backbone: Backbone::Cached,
        slot_input: SlotInput::Features,
        feature_grid: 16,
        num_slots: 8,
        int_size: 32,
        ext_size: 6,
        bck_size: 8,
        mlp_hidden: 64,
        feat: 384,
        decoder_hidden: vec![64, 64],
        num_iterations: 3,
        rel_pos: true,
        background: false,
        ..GoldConfig::default()
    };
    check(&cfg, (128, 128), None);
}

/// The tape against central differences of its own loss: a few coordinates of every
/// tensor, at three seeds of two configurations, skipping coordinates whose step changes
/// the ReLU sign pattern (counted; none may be more than a few).
#[test]
fn analytic_reference_matches_its_own_finite_differences() {
    let lw = LossWeights::default();
    for cfg in [
        GoldConfig {
            rel_pos: true,
            ..gold_train_config()
        },
        feature_input(GoldConfig {
            learned_slots: true,
            ..gold_train_config()
        }),
    ] {
        let (mut checked, mut skipped, mut worst) = (0, 0, (0.0f64, String::new()));
        for s in 0..3 {
            let c = case(&cfg, s, (36, 40));
            let mode = (s % 2 == 0).then_some(5 + s as u32);
            let base = tape_gradient(&c, mode, None, &lw);
            let gall = base
                .grads
                .values()
                .flatten()
                .fold(0.0f64, |a, b| a.max(b.abs()));
            let mut r = rng(3000 + s);
            for spec in cfg.param_table().unwrap() {
                let name = spec.name;
                let n = c.w.tensors[&name].data.len();
                for _ in 0..2 {
                    let i = r.gen_range(0..n);
                    let x0 = c.w.tensors[&name].data[i] as f64;
                    let h = FD_STEP * x0.abs().max(1.0);
                    let at = |d: f64| {
                        // The tape reads f32 weights: the step is the one the f32 holds.
                        let mut cc = Case {
                            w: c.w.clone(),
                            image: c.image.clone(),
                            size: c.size,
                            target: c.target.clone(),
                        };
                        cc.w.tensors.get_mut(&name).unwrap().data[i] = (x0 + d) as f32;
                        let g = tape_gradient(&cc, mode, None, &lw);
                        let dx = cc.w.tensors[&name].data[i] as f64 - x0;
                        (g.loss.total, g.relu_signs, dx)
                    };
                    let (up, su, du) = at(h);
                    let (down, sd, dd) = at(-h);
                    if su != base.relu_signs || sd != base.relu_signs {
                        skipped += 1;
                        continue;
                    }
                    let fd = (up - down) / (du - dd);
                    let g = base.grads[&name][i];
                    let e = (fd - g).abs() / g.abs().max(1e-3 * gall);
                    checked += 1;
                    if e > worst.0 {
                        worst = (
                            e,
                            format!("seed {s} `{name}`[{i}]: tape {g:.6e}, fd {fd:.6e}"),
                        );
                    }
                }
            }
        }
        eprintln!(
            "{checked} coordinates, {skipped} skipped at kinks, worst {:.2e} at {}",
            worst.0, worst.1
        );
        assert!(
            skipped * 20 <= checked,
            "{skipped} of {checked} coordinates at kinks"
        );
        assert!(
            worst.0 <= TAPE_FD_TOL,
            "worst {:.2e} at {}",
            worst.0,
            worst.1
        );
    }
}
