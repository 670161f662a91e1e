//! GOLD backward end to end at a tiny configuration against central finite differences of
//! the CPU reference loss (f64 sums of an f32 forward, `reference::gold`): an oracle
//! independent of the analytic one (tests/gold_grad.rs, which checks every configuration
//! over ten seeds) and kept where it adds to it: the base configuration, and the bi-level
//! surrogate, whose definition only finite differences of the reference's own surrogate
//! pin down. Also the optimiser, the recorded step and the parameter table. Sampled mode
//! (Gumbel noise and reparameterised Gaussian samples from a seed, the same on both sides)
//! and the deterministic one.

use rand::seq::SliceRandom;
use rand::Rng;
use sago_engine::gold::train::{GoldTrainable, LossWeights};
use sago_engine::gold::GoldConfig;
use sago_engine::nn::Graph;
use sago_engine::reference::gold as rg;
use sago_tests::{context, finish, gold_train_config, random_gold_weights, rng};

/// Device loss against the reference loss, relative: ~40 f32 layers each within ~1e-6.
/// Worst measured 1.4e-8 with the raw target (sampled; the loss is dominated by
/// well-conditioned squared errors). The mean-colour target (`target_cells` 1) sums 16
/// values per target value in f32 against the reference's f64, and its squared error
/// doubles that: 1.09e-7 measured. ×3 of that.
const LOSS_TOL: f64 = 3e-7;
/// Gradient coordinates against finite differences (steps {1e-2, 3e-3, 1e-3, 3e-4, 1e-4} ·
/// max(1, |θ|), the best of the five): error |fd − g| / max(|g|, |fd|, 1e-2 · max |g| of
/// the tensor, 1e-3 · max |g| of the model), worst over the sampled coordinates. The f32
/// forward's rounding (large steps) and ReLU kinks crossed by a step (small steps) limit
/// it; the deterministic mode's initial slots (seed 0x5a600001) put an `mlp_ext` ReLU input
/// 2.6e-4 from its kink, which needs the 1e-4 step. Worst measured 6.8e-3 sampled (a conv
/// bias; median 4e-5) and 1.7e-2 deterministic; ×3.
const GRAD_TOL: f64 = 5e-2;
/// A step whose error is under this ends the search for a better one: 1/50 of
/// [`GRAD_TOL`], so it cannot change a verdict, and above the medians measured with all five
/// steps (4e-5 to 2.3e-4), which the logged medians may now exceed, up to this value.
const FD_AGREE: f64 = 1e-3;

#[test]
fn backward_matches_finite_differences_of_reference_loss() {
    fd_check(
        &gold_train_config(),
        (36, 40),
        2,
        &[(Some(7u32), 320usize), (None, 120)],
    );
}

/// The bi-level gradient (`bilevel`, with learned slots and three iterations): only the
/// last iteration's path, passed straight through to the initial slots, against finite
/// differences of the reference's surrogate (`train_loss_bilevel`: the first two
/// iterations at the unperturbed weights). The full gradient differs from it, so a
/// backward that ignored the flag would fail here.
#[test]
fn bilevel_backward_matches_finite_differences_of_the_surrogate() {
    let (cfg, target) = feature_input_config(GoldConfig {
        learned_slots: true,
        bilevel: true,
        num_iterations: 3,
        ..gold_train_config()
    });
    fd_check_target(
        &cfg,
        (36, 40),
        2,
        &[(Some(7u32), 120usize), (None, 80)],
        None,
        Some(&target),
    );
}

/// `base` with cached features as the slot input on a 5×5 grid of 13 channels, slot-relative
/// positions, and random features for them.
fn feature_input_config(base: GoldConfig) -> (GoldConfig, Vec<f32>) {
    let cfg = GoldConfig {
        backbone: sago_engine::gold::Backbone::Cached,
        slot_input: sago_engine::gold::SlotInput::Features,
        feature_grid: 5,
        feat: 13,
        rel_pos: true,
        ..base
    };
    let n = cfg.patches().unwrap();
    let mut r = rng(33);
    let target = (0..n * 13).map(|_| r.gen_range(0.0f32..1.0)).collect();
    (cfg, target)
}

/// Device gradients against finite differences of the reference loss: `per_tensor`
/// coordinates in every parameter tensor, then random ones up to `coords` per mode.
fn fd_check(
    cfg: &GoldConfig,
    size: (usize, usize),
    per_tensor: usize,
    modes: &[(Option<u32>, usize)],
) {
    fd_check_init(cfg, size, per_tensor, modes, None)
}

/// [`fd_check`] with the initial slots drawn from `init` (None: `init_seed` of the mode).
fn fd_check_init(
    cfg: &GoldConfig,
    size: (usize, usize),
    per_tensor: usize,
    modes: &[(Option<u32>, usize)],
    init: Option<u32>,
) {
    fd_check_target(cfg, size, per_tensor, modes, init, None)
}

/// [`fd_check_init`] with the target given ([N, F], backbone `cached`), None: `patch`.
fn fd_check_target(
    cfg: &GoldConfig,
    (h, wd): (usize, usize),
    per_tensor: usize,
    modes: &[(Option<u32>, usize)],
    init: Option<u32>,
    target: Option<&[f32]>,
) {
    let ctx = context();
    let cfg = cfg.clone();
    let w = random_gold_weights(&cfg, 21);
    let lw = LossWeights::default();
    let mut rr = rng(22);
    let image: Vec<f32> = (0..3 * h * wd).map(|_| rr.gen_range(0.0f32..1.0)).collect();
    let model = GoldTrainable::upload(&ctx, &w).unwrap();
    let grads = model.grads(&ctx).unwrap();
    let params = model.params().unwrap();
    for &(seed, coords) in modes {
        let mut g = Graph::new(&ctx).unwrap();
        grads.zero(&mut g.rec);
        let img = g.input("test.image", &[1, 3, h, wd], &image).unwrap();
        let tt = target.map(|t| {
            g.input("test.target", &[t.len() / cfg.feat, cfg.feat], t)
                .unwrap()
        });
        let acts = model
            .forward_target(&mut g, &img, tt.as_ref(), cfg.tau, seed, init)
            .unwrap();
        let parts = model.backward(&mut g, &acts, &grads, &lw, 1.0).unwrap();
        let prog = ctx.build(&g.rec).unwrap();
        ctx.run(&prog).unwrap();
        let got = parts.read(&ctx, &acts, &lw).unwrap();
        let want = rg::train_loss_target(&w, &image, h, wd, target, seed, init, &lw);
        let le = (got.total - want.total).abs() / want.total.abs().max(1.0);
        eprintln!("seed {seed:?}: loss device {got:?}\n  reference {want:?}\n  rel {le:.2e}");
        assert!(le <= LOSS_TOL, "loss {le:.2e}");

        // Coordinates: `per_tensor` in every tensor, the rest at random across all of them.
        let mut picks: Vec<(usize, usize)> = vec![];
        for (pi, p) in params.iter().enumerate() {
            let n = p.tensor.numel();
            for _ in 0..per_tensor {
                picks.push((pi, rr.gen_range(0..n)));
            }
        }
        let total: usize = params.iter().map(|p| p.tensor.numel()).sum();
        while picks.len() < coords {
            let mut at = rr.gen_range(0..total);
            let mut pi = 0;
            while at >= params[pi].tensor.numel() {
                at -= params[pi].tensor.numel();
                pi += 1;
            }
            picks.push((pi, at));
        }
        picks.shuffle(&mut rr);
        let dev: Vec<Vec<f32>> = params
            .iter()
            .map(|p| grads.by_name[&p.tensor.name].download(&ctx).unwrap())
            .collect();
        let gall = dev
            .iter()
            .flatten()
            .fold(0.0f64, |a, &b| a.max((b as f64).abs()));
        let mut worst = (0.0f64, String::new());
        let mut errs = vec![];
        let mut wv = w.clone();
        for &(pi, i) in &picks {
            let p = &params[pi];
            let gd = &dev[pi];
            let gmax = gd.iter().fold(0.0f64, |a, &b| a.max((b as f64).abs()));
            let an = gd[i] as f64;
            let x0 = wv.tensors[&p.name].data[i];
            let mut at = |v: f32| {
                wv.tensors.get_mut(&p.name).unwrap().data[i] = v;
                match cfg.bilevel {
                    // The bi-level gradient is that of the surrogate around the weights.
                    true => rg::train_loss_bilevel(&wv, &w, &image, h, wd, target, seed, init, &lw),
                    false => rg::train_loss_target(&wv, &image, h, wd, target, seed, init, &lw),
                }
                .total
            };
            // The best of five steps: large ones drown f32 rounding, small ones cross
            // fewer ReLU kinks. The middle step first, and no further once one agrees
            // within FD_AGREE: the loss evaluations are the test's whole cost.
            let mut e = f64::INFINITY;
            let mut fd = 0.0;
            for rel in [1e-3f32, 3e-3, 3e-4, 1e-2, 1e-4] {
                if e <= FD_AGREE {
                    break;
                }
                let step = rel * x0.abs().max(1.0);
                let (up, down) = (at(x0 + step), at(x0 - step));
                let d = (up - down) / ((x0 + step) as f64 - (x0 - step) as f64);
                let ei = (d - an).abs() / an.abs().max(d.abs()).max(1e-2 * gmax).max(1e-3 * gall);
                if ei < e {
                    (e, fd) = (ei, d);
                }
            }
            at(x0);
            errs.push(e);
            if e > worst.0 {
                worst = (e, format!("{}[{i}]: device {an:.6e}, fd {fd:.6e}", p.name));
            }
        }
        errs.sort_by(|a, b| a.partial_cmp(b).unwrap());
        eprintln!(
            "seed {seed:?}: max |grad| {gall:.3e}, {} coordinates over {} tensors, median {:.2e}, 95th {:.2e}, worst {:.2e} ({})",
            picks.len(),
            params.len(),
            errs[errs.len() / 2],
            errs[errs.len() * 95 / 100],
            worst.0,
            worst.1
        );
        assert!(worst.0 <= GRAD_TOL, "worst {:.2e}: {}", worst.0, worst.1);
        drop((prog, g, img, tt, acts, parts));
    }
    drop((grads, params, model));
    finish(ctx);
}

/// Adam after ∞-norm clipping against the CPU Adam on host-clipped gradients: f32 steps of
/// size ≤ lr. Worst measured 6.0e-8 (one f32 ulp of a parameter near 1); ×16.
const OPT_TOL: f64 = 1e-6;

#[test]
fn optimiser_clips_by_inf_norm_then_steps_each_group() {
    use sago_engine::gold::train::GoldOptimizer;
    use sago_engine::optim::AdamConfig;
    let ctx = context();
    let cfg = gold_train_config();
    let w = random_gold_weights(&cfg, 31);
    let model = GoldTrainable::upload(&ctx, &w).unwrap();
    let grads = model.grads(&ctx).unwrap();
    let params = model.params().unwrap();
    // Random gradients with one large entry, so the clip engages (norm 3 → factor 0.05/3).
    // It is the last element of the largest tensor, past the first workgroup's span of
    // `nn_clip`, so an element the norm pass skips shows as a wrong norm.
    let mut rr = rng(32);
    let mut host_g = vec![];
    let largest = (0..params.len())
        .max_by_key(|&i| params[i].tensor.numel())
        .unwrap();
    assert!(params[largest].tensor.numel() > 256 * 16 + 1);
    for (i, p) in params.iter().enumerate() {
        let mut gv: Vec<f32> = (0..p.tensor.numel())
            .map(|_| rr.gen_range(-0.2f32..0.2))
            .collect();
        if i == largest {
            *gv.last_mut().unwrap() = -3.0;
        }
        ctx.upload(
            &grads.by_name[&p.tensor.name].buf,
            0,
            bytemuck::cast_slice(&gv),
        )
        .unwrap();
        host_g.push(gv);
    }
    let adam = AdamConfig {
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
    };
    let opt = GoldOptimizer::new(&ctx, &model, &grads, adam, Some(0.05)).unwrap();
    let (lr_e, lr_d) = (1e-3f32, 1e-2f32);
    let norm = opt.step(&ctx, 1, (lr_e, lr_d)).unwrap();
    assert_eq!(norm, 3.0);
    let coef = 0.05 / (3.0 + 1e-6);
    let mut worst = 0.0f64;
    for (p, gv) in params.iter().zip(&host_g) {
        let mut want = w.tensors[&p.name].data.clone();
        let clipped: Vec<f32> = gv.iter().map(|&g| g * coef as f32).collect();
        let (mut m, mut v) = (vec![0.0; want.len()], vec![0.0; want.len()]);
        let lr = if p.encoder { lr_e } else { lr_d };
        sago_engine::reference::adam::adam_step(
            &mut want,
            &clipped,
            &mut m,
            &mut v,
            lr as f64,
            1,
            (0.9, 0.999, 1e-8),
            None,
        );
        let got = p.tensor.download(&ctx).unwrap();
        for (a, b) in got.iter().zip(&want) {
            worst = worst.max((*a as f64 - *b as f64).abs());
        }
        // The first Adam step is lr · g / (|g| + ε), nearly ±lr, so the group's rate shows
        // (ε matters where the clipped gradient is within a few ε of 0).
        let moved = (got[0] as f64 - w.tensors[&p.name].data[0] as f64).abs();
        let c = clipped[0].abs() as f64;
        let step = lr as f64 * c / (c + 1e-8);
        assert!(
            (moved - step).abs() < 1e-4 * lr as f64 + 1e-6,
            "{}: moved {moved}, expected {step}",
            p.name
        );
    }
    eprintln!("optimiser vs reference: worst |Δθ| {worst:.2e}");
    assert!(worst <= OPT_TOL, "{worst:.2e}");
    drop((opt, grads, params, model));
    finish(ctx);
}

/// A recorded batch step (`GoldStepper`, re-run while its setting holds) against the same
/// step recorded per image (one graph and program per image, gradients accumulated, then
/// the optimiser), each step from the same parameters. The batch step forms each linear
/// layer's parameter gradients once over all images' rows (`BatchWeights`), so those sums
/// run in another order: gradients agree to f32 rounding of a reordered sum, relative to
/// each tensor's largest entry. Worst measured 8.4e-7 over these steps.
const STEP_GRAD_TOL: f64 = 1e-5;
/// Losses: equal in every step measured.
const STEP_TOL: f64 = 1e-6;
/// Parameters after Adam, relative to max(|p|, 1), where their gradient stands above its
/// tensor's rounding level: worst measured 6e-8. Below it Adam, which divides each entry
/// by its own magnitude, amplifies the summation order: the decoder output's bias, a sum
/// that cancels to 5e-7 of its tensor's largest entry, came out 4.9e-7 against 5.7e-7 when
/// a lockstep batch decodes all its pixels in one product, and its parameter then
/// differed by 1.2e-5 after one step and 5.6e-5 after two.
const STEP_PARAM_TOL: f64 = 1e-6;
#[test]
fn recorded_step_matches_per_image_steps_and_records_once_per_structure() {
    let ctx = context();
    // Each configuration with and without a background slot: the CNN's slot input; cached
    // features whose rows up to the keys and values the batch step records once for all
    // images (4 × 4 cells of 12: every image's part starts on a binding boundary); and
    // features it records per image (5 × 5 of 13). Without a background, the images whose
    // keys and attention rows start on binding boundaries (8 × 8 and 4 × 4 cells, not
    // 5 × 5) record their slot attention once for the batch, in lockstep, whenever every
    // image draws noise or none does; with the slot inputs shared (4 × 4 cells of 12),
    // their decoder too.
    let base = gold_train_config();
    for background in [true, false] {
        let cnn = GoldConfig {
            background,
            ..base.clone()
        };
        let (shared, lockstep) = check_recorded_step(&ctx, &cnn, None);
        assert!(!shared);
        assert_eq!(lockstep, !background, "CNN input, background {background}");
        for (grid, feat, shares, tiles) in [(4, 12, true, true), (5, 13, false, false)] {
            let cfg = GoldConfig {
                feature_grid: grid,
                feat,
                background,
                ..feature_input_config(base.clone()).0
            };
            let (shared, lockstep) = check_recorded_step(&ctx, &cfg, Some(grid * grid * feat));
            let what = format!("{grid}×{grid} cells of {feat}, background {background}");
            assert_eq!(shared, shares, "{what}: slot inputs shared");
            assert_eq!(lockstep, tiles && !background, "{what}: lockstep");
        }
    }
    finish(ctx);
}

/// One configuration of [`recorded_step_matches_per_image_steps_and_records_once_per_structure`]:
/// `target` is each image's feature count (None: the model makes no target). Returns
/// whether the step recorded the slot attention's inputs once for the batch, and whether
/// it recorded the images in lockstep wherever their noise allows it (never for a batch
/// mixing sampled and deterministic images).
fn check_recorded_step(
    ctx: &sago_engine::Context,
    cfg: &GoldConfig,
    target: Option<usize>,
) -> (bool, bool) {
    use sago_engine::gold::step::{GoldStepper, StepImage, StepSetting};
    use sago_engine::gold::train::GoldOptimizer;
    use sago_engine::optim::AdamConfig;
    let w = random_gold_weights(cfg, 41);
    let adam = AdamConfig {
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
    };
    let new_parts = || {
        let model = GoldTrainable::upload(ctx, &w).unwrap();
        let grads = model.grads(ctx).unwrap();
        let opt = GoldOptimizer::new(ctx, &model, &grads, adam, Some(0.05)).unwrap();
        (model, grads, opt)
    };
    let (m, g, o) = new_parts();
    let mut stepper = GoldStepper::new(m, g, o);
    let (model, grads, opt) = new_parts();
    let s = cfg.image_size;
    let mut rr = rng(42);
    let lw = LossWeights::default();
    let lr = (1e-3f32, 2e-3f32);
    // Sampled forwards, new seeds at every step and a new τ at step 3 (run-time words:
    // one recording); sampled and deterministic forwards mixed at step 4 (a second), as
    // evaluation-style steps mix them; deterministic ones with fresh initial draws at
    // step 5 (a third).
    let at = |t: u32| {
        vec![
            (Some(7 + t), None),
            (Some(9 + t), None),
            (Some(11 + t), None),
        ]
    };
    let steps = [
        (1u32, 0.7f32, at(1)),
        (2, 0.7, at(2)),
        (3, 0.4, at(3)),
        (
            4,
            0.4,
            vec![(None, None), (Some(5), None), (Some(13), Some(3))],
        ),
        (5, 0.4, vec![(None, Some(4)), (None, None), (None, Some(6))]),
    ];
    let mut lockstep = vec![];
    for (t, tau, draws) in steps {
        let images: Vec<Vec<f32>> = (0..draws.len())
            .map(|_| (0..3 * s * s).map(|_| rr.gen_range(0.0f32..1.0)).collect())
            .collect();
        let targets: Vec<Vec<f32>> = (0..draws.len())
            .map(|_| {
                (0..target.unwrap_or(0))
                    .map(|_| rr.gen_range(0.0f32..1.0))
                    .collect()
            })
            .collect();
        let batch: Vec<StepImage> = images
            .iter()
            .zip(&targets)
            .map(|(im, tg)| StepImage {
                image: im,
                h: s,
                w: s,
                target: target.map(|_| tg.as_slice()),
            })
            .collect();
        let setting = StepSetting {
            tau,
            draws: draws.clone(),
            loss: lw,
        };
        let got = stepper.step(ctx, &batch, &setting, t, lr).unwrap();
        // The same step one image at a time.
        let scale = 1.0 / draws.len() as f32;
        let mut want_losses = vec![];
        for (b, (im, &(seed, init))) in images.iter().zip(&draws).enumerate() {
            let mut gr = Graph::new(ctx).unwrap();
            if b == 0 {
                grads.zero(&mut gr.rec);
            }
            let img = gr.input("img", &[1, 3, s, s], im).unwrap();
            let tg = match target {
                Some(_) => {
                    let n = cfg.patches().unwrap();
                    Some(gr.input("target", &[n, cfg.feat], &targets[b]).unwrap())
                }
                None => None,
            };
            let acts = model
                .forward_target(&mut gr, &img, tg.as_ref(), tau, seed, init)
                .unwrap();
            let parts = model.backward(&mut gr, &acts, &grads, &lw, scale).unwrap();
            let prog = ctx.build(&gr.rec).unwrap();
            ctx.run(&prog).unwrap();
            want_losses.push(parts.read(ctx, &acts, &lw).unwrap());
        }
        let mut worst_grad = 0.0f64;
        for (name, gb) in &grads.by_name {
            let a = stepper.grads.by_name[name].download(ctx).unwrap();
            let b = gb.download(ctx).unwrap();
            let scale = b.iter().fold(1e-12f64, |m, v| m.max(v.abs() as f64));
            for (x, y) in a.iter().zip(&b) {
                worst_grad = worst_grad.max((*x as f64 - *y as f64).abs() / scale);
            }
        }
        eprintln!("step {t}: worst gradient difference {worst_grad:.2e}");
        assert!(
            worst_grad <= STEP_GRAD_TOL,
            "step {t}: gradients differ by {worst_grad:.2e}"
        );
        let norm = opt.step(ctx, t, lr).unwrap();
        let e = (got.grad_norm as f64 - norm as f64).abs() / (norm as f64).max(1e-12);
        assert!(
            e <= STEP_GRAD_TOL,
            "step {t}: gradient norms {} against {norm}",
            got.grad_norm
        );
        for (a, b) in got.losses.iter().zip(&want_losses) {
            let e = (a.total - b.total).abs() / b.total.abs().max(1.0);
            assert!(
                e <= STEP_TOL,
                "step {t}: loss {} against {}",
                a.total,
                b.total
            );
        }
        // Every parameter entry whose gradient stands above its tensor's rounding level
        // (the gradient check's STEP_GRAD_TOL of the tensor's largest entry); below it the
        // gradient's sign is not defined at f32 precision, and Adam, which divides each
        // entry by its own magnitude, moves it by any fraction of the learning rate.
        let mut worst = 0.0f64;
        let mut noise = 0usize;
        for (pa, pb) in stepper.opt.params.iter().zip(&opt.params) {
            let (a, b) = (
                pa.tensor.download(ctx).unwrap(),
                pb.tensor.download(ctx).unwrap(),
            );
            let g = grads.by_name[&pb.tensor.name].download(ctx).unwrap();
            let scale = g.iter().fold(0.0f64, |m, v| m.max(v.abs() as f64));
            for ((x, y), gi) in a.iter().zip(&b).zip(&g) {
                if *gi != 0.0 && (gi.abs() as f64) <= STEP_GRAD_TOL * scale {
                    noise += 1;
                    continue;
                }
                worst = worst.max((*x as f64 - *y as f64).abs() / y.abs().max(1.0) as f64);
            }
        }
        eprintln!("step {t}: {noise} parameter entries with gradients at the rounding level");
        eprintln!("step {t}: worst parameter difference {worst:.2e}");
        assert!(
            worst <= STEP_PARAM_TOL,
            "step {t}: parameters differ by {worst:.2e}"
        );
        // The next step starts both from the same parameters, so each step's comparison
        // measures that step's summation order alone.
        for (pa, pb) in stepper.opt.params.iter().zip(&opt.params) {
            let a = pa.tensor.download(ctx).unwrap();
            ctx.upload(&pb.tensor.buf, 0, bytemuck::cast_slice(&a))
                .unwrap();
        }
        let want_recordings = match t {
            1..=3 => 1,
            4 => 2,
            _ => 3,
        };
        assert_eq!(stepper.recordings, want_recordings, "step {t}");
        lockstep.push(stepper.lockstep());
    }
    // Lockstep at every step whose images agree on the noise, or at none.
    let uniform = [true, true, true, false, true];
    let locked = lockstep == uniform;
    assert!(
        locked || lockstep.iter().all(|l| !l),
        "lockstep by step: {lockstep:?}"
    );
    assert!(stepper.recorded_bytes() > 0);
    let shared = stepper.shares_slot_inputs();
    // A batch whose images disagree with the noise draws is refused, not run.
    let im = vec![0.5f32; 3 * s * s];
    let tg = vec![0.5f32; target.unwrap_or(0)];
    let one = [StepImage {
        image: &im,
        h: s,
        w: s,
        target: target.map(|_| tg.as_slice()),
    }];
    let setting = StepSetting {
        tau: 0.7,
        draws: at(5),
        loss: lw,
    };
    let err = stepper.step(ctx, &one, &setting, 5, lr).unwrap_err();
    assert!(err.to_string().contains("noise draws"), "{err}");
    // So is a temperature that is not positive.
    let zero_tau = StepSetting {
        tau: 0.0,
        draws: at(5)[..1].to_vec(),
        loss: lw,
    };
    let err = stepper.step(ctx, &one, &zero_tau, 5, lr).unwrap_err();
    assert!(err.to_string().contains("temperature"), "{err}");
    drop((stepper, opt, grads, model));
    (shared, locked)
}

/// The parameter table is the one list: for configurations that add and drop tensors
/// (background, relative positions or the table, learned slots, cached features without
/// the CNN), the trainable parameters are exactly its rows in its order, their row blocks
/// tile each tensor, every device tensor the upload names is one of its rows, and
/// `init_weights` starts each row as its initialiser says.
#[test]
fn parameters_and_initial_weights_follow_the_parameter_table() {
    use sago_engine::gold::train::init_weights;
    use sago_engine::gold::{Init, ParamGroup};
    let ctx = context();
    let base = gold_train_config();
    let configs = [
        base.clone(),
        GoldConfig {
            background: false,
            rel_pos: true,
            ..base.clone()
        },
        GoldConfig {
            learned_slots: true,
            ..base.clone()
        },
        feature_input_config(base.clone()).0,
    ];
    for cfg in configs {
        let table = cfg.param_table().unwrap();
        let names: Vec<&str> = table.iter().map(|p| p.name.as_str()).collect();
        let mut unique = names.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), names.len(), "names repeat");
        let w = init_weights(&cfg, 5).unwrap();
        assert_eq!(w.tensors.len(), table.len());
        for p in &table {
            let data = &w.tensors[&p.name].data;
            assert_eq!(data.len(), p.shape.iter().product::<usize>(), "{}", p.name);
            let group = match p.name.starts_with("ocl_encoder") {
                true => ParamGroup::Encoder,
                false => ParamGroup::Decoder,
            };
            assert_eq!(p.group, group, "{}", p.name);
            match p.init {
                Init::Const(v) => assert!(data.iter().all(|&x| x == v), "{}", p.name),
                Init::Uniform { gain } => {
                    let fan: usize = p.shape[1..].iter().product::<usize>().max(1);
                    let bound = (gain / fan as f32).sqrt();
                    assert!(data.iter().all(|x| x.abs() <= bound), "{}", p.name);
                    // Not a constant: the draw reached every tensor.
                    assert!(data.iter().any(|&x| x != data[0]) || data.len() == 1);
                }
                Init::Normal { std } => {
                    let rms = (data.iter().map(|x| x * x).sum::<f32>() / data.len() as f32).sqrt();
                    assert!(rms > 0.2 * std && rms < 5.0 * std, "{}: rms {rms}", p.name);
                }
            }
        }
        let model = GoldTrainable::upload(&ctx, &w).unwrap();
        let params = model.params().unwrap();
        let mut order: Vec<&str> = params.iter().map(|p| p.name.as_str()).collect();
        order.dedup();
        assert_eq!(
            order, names,
            "the parameters are the table's rows in its order"
        );
        for spec in &table {
            let blocks: Vec<_> = params.iter().filter(|p| p.name == spec.name).collect();
            let held: usize = blocks.iter().map(|p| p.tensor.numel()).sum();
            assert_eq!(held, spec.shape.iter().product::<usize>(), "{}", spec.name);
            assert!(blocks.iter().all(|p| p.shape == spec.shape));
        }
        for name in model.model.by_name.keys() {
            assert!(
                names.contains(&name.as_str()),
                "`{name}` is not in the table"
            );
        }
        drop((params, model));
    }
    finish(ctx);
}
