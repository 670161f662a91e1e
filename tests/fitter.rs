//! The fit's device phases one at a time (`sago_engine::fitter`): the view program, the
//! optimiser step, the 3D regulariser, densification and evaluation renders, and the
//! state a fit continues from, on small scenes at awkward sizes.

use sago_engine::densify::DensifyParams;
use sago_engine::fitter::{Fitter, FitterSetup, ViewInputs, GROUPS};
use sago_engine::raster::{Camera, GaussianBuffers, GaussiansHost, Precision, Rasterizer};
use sago_engine::{Context, Error};
use sago_tests::{camera, context, finish, scene};

/// Two views (the second shifted sideways) of `w`×`h`, a smooth image each, and K = 2
/// masks (left and right half) coded 0 and 1.
struct Views {
    cams: Vec<Camera>,
    images: Vec<Vec<u8>>,
    masks: Vec<f32>,
    codes: Vec<u32>,
}

fn views(w: u32, h: u32) -> Views {
    let mut second = camera(w, h);
    second.viewmat[0][3] = 0.2;
    let px = (w * h) as usize;
    let image = |s: u32| -> Vec<u8> {
        (0..px * 3)
            .map(|i| ((i as u32 * 7 + s * 31) % 200 + 20) as u8)
            .collect()
    };
    let mut masks = vec![0.0f32; 2 * px];
    for p in 0..px {
        let left = (p as u32 % w) < w / 2;
        masks[if left { p } else { px + p }] = 1.0;
    }
    Views {
        cams: vec![camera(w, h), second],
        images: vec![image(0), image(1)],
        masks,
        codes: vec![0, 1],
    }
}

fn setup(w: u32, h: u32, channels: usize) -> FitterSetup {
    FitterSetup {
        width: w,
        height: h,
        codebook: (0..2 * channels).map(|i| (i as f32 * 0.37).sin()).collect(),
        codes: 2,
        masks_per_view: 2,
        loss: Default::default(),
        lambda_feature: 1.0,
        adam: Default::default(),
        selective_adam: false,
        lambda_3d: 2.0,
        reg3d_k: 3,
        densify: true,
    }
}

fn fitter<'c>(ctx: &'c Context, v: &Views, g: &GaussiansHost, w: u32, h: u32) -> Fitter<'c> {
    let inputs: Vec<ViewInputs> = (0..v.cams.len())
        .map(|i| ViewInputs {
            camera: v.cams[i].clone(),
            image: &v.images[i],
            masks: &v.masks,
            codes: &v.codes,
        })
        .collect();
    Fitter::new(ctx, setup(w, h, g.channels), g, &inputs).unwrap()
}

/// Photometric loss of view `v` after `f`'s next view step.
fn loss_of(f: &mut Fitter, v: usize) -> f64 {
    f.view_step(v).unwrap();
    f.losses().unwrap().photometric
}

#[test]
fn view_step_renders_as_the_rasterizer_and_is_repeatable() {
    let ctx = context();
    // 0 Gaussians (the loss of a black render), 1, and many at a size that is not a
    // multiple of the tile.
    for (n, w, h) in [(0usize, 17u32, 9u32), (1, 16, 16), (300, 37, 23)] {
        let v = views(w, h);
        let g = scene(n, 3, 1, 5 + n as u64);
        let mut f = fitter(&ctx, &v, &g, w, h);
        f.set_sh_degree(1);
        let a = f.view_step(1).unwrap();
        let la = f.losses().unwrap();
        let ra = f.last_render().unwrap();
        assert!(la.photometric.is_finite() && la.photometric > 0.0, "n {n}");
        assert!(la.feature.is_finite() && la.feature >= 0.0, "n {n}");
        assert_eq!(la.reg3d, 0.0);
        if n == 0 {
            assert_eq!(a.intersections, 0);
            assert!(ra.iter().all(|&x| x == 0.0));
        } else {
            assert!(a.intersections > 0, "n {n}");
        }
        // Without an update in between the same view gives the same loss and render.
        let b = f.view_step(1).unwrap();
        assert_eq!(a.intersections, b.intersections);
        assert_eq!(f.losses().unwrap().photometric, la.photometric);
        assert_eq!(f.last_render().unwrap(), ra);
        // The evaluation render is the rasterizer's render of the same Gaussians.
        let mut r = Rasterizer::new(&ctx, (n as u32).max(1), 1 << 16).unwrap();
        let buffers = GaussianBuffers::upload_with(&ctx, &g, Precision::for_device(&ctx)).unwrap();
        let want = r.render(&buffers, &v.cams[1], 1, [0.0; 3]).unwrap();
        let got = f.render(1, None).unwrap();
        assert_eq!(got.len(), want.rgb.len());
        let worst = got
            .iter()
            .zip(&want.rgb)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "n {n}: evaluation render differs by {worst}");
        assert_eq!(got, ra, "n {n}: view step and evaluation render differ");
        // A view that does not exist is an error naming it.
        match f.view_step(2) {
            Err(Error::Invalid(m)) => assert!(m.contains("view 2 of 2"), "{m}"),
            other => panic!("view 2 accepted: {other:?}"),
        }
        drop((f, r, buffers));
    }
    finish(ctx);
}

#[test]
fn optimiser_steps_lower_the_loss_and_zero_rates_change_nothing() {
    let ctx = context();
    let (w, h) = (24, 20);
    let v = views(w, h);
    let g = scene(200, 2, 0, 9);
    let mut f = fitter(&ctx, &v, &g, w, h);
    // Zero learning rates: Adam moves nothing.
    f.view_step(0).unwrap();
    f.optimiser_step(1, [0.0; 7]).unwrap();
    let same = f.download().unwrap();
    assert_eq!(same.means, g.means);
    assert_eq!(same.sh, g.sh);
    assert_eq!(same.features, g.features);
    // Colour and opacity rates: the view's loss falls over a few steps.
    let first = loss_of(&mut f, 0);
    for t in 2..=30 {
        f.view_step(0).unwrap();
        f.optimiser_step(t, [0.0, 0.0, 0.0, 0.05, 0.05, 0.0, 0.01])
            .unwrap();
    }
    let last = loss_of(&mut f, 0);
    // 29 steps at these rates took 0.40 to 0.33 when written: a clear fall, not a fit.
    assert!(last < 0.9 * first, "loss {first} -> {last}");
    let moved = f.download().unwrap();
    assert_eq!(moved.means, g.means, "means had a zero rate");
    assert_ne!(moved.sh, g.sh);
    drop(f);
    finish(ctx);
}

/// Colour-only steps: the photometric loss and the colour gradients of an identity step
/// (the same render), while the features and their Adam moments stay as they were; the
/// colour falls as with identity steps.
#[test]
fn colour_steps_fit_colour_and_leave_the_features() {
    let ctx = context();
    let (w, h) = (24, 20);
    let v = views(w, h);
    let g = scene(200, 2, 0, 9);
    let mut f = fitter(&ctx, &v, &g, w, h);
    f.view_step(0).unwrap();
    let with_identity = f.losses().unwrap().photometric;
    f.colour_step(0).unwrap();
    let colour_only = f.losses().unwrap().photometric;
    assert!(
        (with_identity - colour_only).abs() <= 1e-6 * with_identity.abs().max(1e-6),
        "{with_identity} vs {colour_only}"
    );
    let state0 = f.state_arrays().unwrap();
    let first = colour_only;
    let rates = [0.0, 0.0, 0.0, 0.05, 0.05, 0.0, 0.01];
    for t in 1..=30 {
        f.colour_step(0).unwrap();
        f.colour_optimiser_step(t, rates).unwrap();
    }
    let last = loss_of(&mut f, 0);
    assert!(last < 0.9 * first, "loss {first} -> {last}");
    let moved = f.download().unwrap();
    assert_ne!(moved.sh, g.sh);
    assert_eq!(
        moved.features, g.features,
        "a colour step moved the features"
    );
    let moments = |st: &[(String, Vec<f32>)]| -> Vec<Vec<f32>> {
        st.iter()
            .filter(|(n, _)| n.contains("features"))
            .map(|(_, a)| a.clone())
            .collect()
    };
    let before = moments(&state0);
    assert!(!before.is_empty(), "no feature moments in the state");
    assert_eq!(moments(&f.state_arrays().unwrap()), before);
    // An identity step after them updates the features again.
    f.view_step(0).unwrap();
    f.optimiser_step(31, rates).unwrap();
    assert_ne!(f.download().unwrap().features, g.features);
    drop(f);
    finish(ctx);
}

#[test]
fn regulariser_adds_its_loss_and_densification_compacts_every_array() {
    let ctx = context();
    let (w, h) = (33, 17);
    let v = views(w, h);
    let mut g = scene(129, 4, 0, 13);
    // Every other Gaussian nearly transparent: a prune-only step keeps the rest.
    for (i, o) in g.opacity_logits.iter_mut().enumerate() {
        *o = if i % 2 == 0 { 3.0 } else { -12.0 };
    }
    let mut f = fitter(&ctx, &v, &g, w, h);
    f.view_step(0).unwrap();
    assert_eq!(f.losses().unwrap().reg3d, 0.0);
    // Samples 0, 10, 20 with three neighbours each; a trailing partial group is ignored.
    let idx: Vec<u32> = [0u32, 1, 2, 3, 10, 11, 12, 13, 20, 21, 22, 23, 30, 31].to_vec();
    f.regularise(&idx).unwrap();
    let reg = f.losses().unwrap().reg3d;
    assert!(reg > 0.0 && reg.is_finite(), "{reg}");
    f.optimiser_step(1, [1e-3; 7]).unwrap();
    let p = DensifyParams {
        grad_threshold: f32::INFINITY,
        clone_scale: 0.0,
        min_opacity: 0.005,
        size_tests: None,
        grow: false,
        seed: 1,
    };
    let kept = f.densify(&p, 0).unwrap();
    assert_eq!(kept, 65);
    assert_eq!(f.len(), 65);
    let now = f.download().unwrap();
    assert_eq!(now.len(), 65);
    assert_eq!(now.features.len(), 65 * 4);
    let state = f.state_arrays().unwrap();
    for (name, a) in &state {
        let per = match name.trim_start_matches(['m', 'v']).trim_start_matches('.') {
            "means" | "log_scales" | "sh" => 3,
            "quats" | "features" => 4,
            _ => 1,
        };
        assert_eq!(a.len(), 65 * per, "{name}");
    }
    // The programs follow the new count: the next steps run and stay finite.
    let l = loss_of(&mut f, 1);
    assert!(l.is_finite());
    f.optimiser_step(2, [1e-3; 7]).unwrap();
    drop(f);
    finish(ctx);
}

#[test]
fn state_round_trips_and_mismatches_are_refused() {
    let ctx = context();
    let (w, h) = (16, 15);
    let v = views(w, h);
    let g = scene(40, 3, 1, 21);
    let mut a = fitter(&ctx, &v, &g, w, h);
    for t in 1..=3 {
        a.view_step(t as usize % 2).unwrap();
        a.optimiser_step(t, [1e-3; 7]).unwrap();
    }
    let state = a.state_arrays().unwrap();
    assert_eq!(state.len(), 2 * GROUPS.len() + 3);
    let gaussians = a.download().unwrap();
    let mut b = fitter(&ctx, &v, &gaussians, w, h);
    b.load_state(&|name| state.iter().find(|s| s.0 == name).map(|s| &s.1[..]))
        .unwrap();
    assert_eq!(b.state_arrays().unwrap(), state);
    // The same next step from either.
    a.view_step(0).unwrap();
    b.view_step(0).unwrap();
    a.optimiser_step(4, [1e-3; 7]).unwrap();
    b.optimiser_step(4, [1e-3; 7]).unwrap();
    assert_eq!(a.download().unwrap().means, b.download().unwrap().means);
    // Missing or mis-sized moments are refused by name.
    let err = b.load_state(&|_| None).unwrap_err().to_string();
    assert!(err.contains("no moments of `means`"), "{err}");
    let short = [0.0f32; 3];
    let err = b
        .load_state(&|name| {
            state.iter().find(|s| s.0 == name).map(|s| {
                if name == "v.sh" {
                    &short[..]
                } else {
                    &s.1[..]
                }
            })
        })
        .unwrap_err()
        .to_string();
    assert!(err.contains("`sh`") && err.contains("wrong size"), "{err}");
    // Views that do not fit the setup are refused when the fitter is made.
    let bad = ViewInputs {
        camera: camera(w + 1, h),
        image: &v.images[0],
        masks: &v.masks,
        codes: &v.codes,
    };
    match Fitter::new(&ctx, setup(w, h, 3), &g, &[bad]) {
        Err(Error::Invalid(m)) => assert!(m.contains("view 0 is 17x15"), "{m}"),
        Err(other) => panic!("{other}"),
        Ok(_) => panic!("a 17x15 view accepted for a 16x15 fit"),
    }
    drop((a, b));
    finish(ctx);
}
