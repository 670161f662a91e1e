//! Engine plumbing on a real device: reflection against the Pod mirrors, binding errors,
//! leak detection, perf counters.

use sago_engine::kernel::Access;
use sago_engine::kernels;
use sago_engine::ops::scan::{ArgsEntry, DispatchArgsPush, ScanPush};
use sago_engine::ops::sort::SortPush;
use sago_engine::raster::{BinPush, ProjectPush, RasterPush, RenderIdsPush, TileRangesPush};
use sago_engine::{Dispatch, Error, MemoryLocation, Recording};
use sago_tests::{context, finish};

#[test]
fn push_constant_mirrors_match_reflection() {
    let (size, fields) = ScanPush::layout();
    for k in [&kernels::SCAN_REDUCE, &kernels::SCAN_DOWNSWEEP] {
        k.check_push_layout(size, &fields).unwrap();
    }
    let (size, fields) = SortPush::layout();
    for k in [
        &kernels::SORT_HISTOGRAM,
        &kernels::SORT_HISTOGRAM_KEY64,
        &kernels::SORT_SCATTER,
        &kernels::SORT_SCATTER_KEY64,
    ] {
        k.check_push_layout(size, &fields).unwrap();
    }
    let (size, fields) = DispatchArgsPush::layout();
    kernels::DISPATCH_ARGS
        .check_push_layout(size, &fields)
        .unwrap();
    let (s, f) = ProjectPush::layout();
    kernels::PROJECT.check_push_layout(s, &f).unwrap();
    kernels::PROJECT_BWD.check_push_layout(s, &f).unwrap();
    let (s, f) = BinPush::layout();
    kernels::BIN.check_push_layout(s, &f).unwrap();
    let (s, f) = TileRangesPush::layout();
    kernels::TILE_RANGES.check_push_layout(s, &f).unwrap();
    let (s, f) = RasterPush::layout();
    kernels::RASTER_FWD.check_push_layout(s, &f).unwrap();
    kernels::RASTER_BWD.check_push_layout(s, &f).unwrap();
    kernels::RASTER_BWD_CAS.check_push_layout(s, &f).unwrap();
    let (s, f) = sago_engine::optim::AdamPush::layout();
    kernels::ADAM.check_push_layout(s, &f).unwrap();
    kernels::ADAM_F16.check_push_layout(s, &f).unwrap();
    use sago_engine::loss::{BlurPush, LossGradPush, PixelsPush};
    let (s, f) = PixelsPush::layout();
    kernels::LOSS_TERMS.check_push_layout(s, &f).unwrap();
    kernels::LOSS_SSIM.check_push_layout(s, &f).unwrap();
    let (s, f) = BlurPush::layout();
    kernels::BLUR.check_push_layout(s, &f).unwrap();
    let (s, f) = LossGradPush::layout();
    kernels::LOSS_GRAD.check_push_layout(s, &f).unwrap();
    let (s, f) = sago_engine::loss::FeatureLossPush::layout();
    kernels::LOSS_FEATURES.check_push_layout(s, &f).unwrap();
    kernels::LOSS_FEATURES_F16.check_push_layout(s, &f).unwrap();
    let (s, f) = RenderIdsPush::layout();
    kernels::RENDER_IDS.check_push_layout(s, &f).unwrap();
    use sago_engine::densify::{
        DensifyApplyPush, DensifyMarkPush, DensifyStatsPush, OpacityResetPush,
    };
    let (s, f) = DensifyStatsPush::layout();
    kernels::DENSIFY_STATS.check_push_layout(s, &f).unwrap();
    let (s, f) = DensifyMarkPush::layout();
    kernels::DENSIFY_MARK.check_push_layout(s, &f).unwrap();
    let (s, f) = DensifyApplyPush::layout();
    for k in [
        &kernels::DENSIFY_APPLY,
        &kernels::DENSIFY_APPLY_MEANS,
        &kernels::DENSIFY_APPLY_F16,
    ] {
        k.check_push_layout(s, &f).unwrap();
    }
    let (s, f) = OpacityResetPush::layout();
    kernels::OPACITY_RESET.check_push_layout(s, &f).unwrap();
    let (s, f) = sago_engine::reg3d::Reg3dPush::layout();
    kernels::REG3D.check_push_layout(s, &f).unwrap();
    kernels::REG3D_CAS.check_push_layout(s, &f).unwrap();
    use sago_engine::nn;
    let (s, f) = nn::GemmPush::layout();
    for k in [
        &kernels::NN_GEMM,
        &kernels::NN_GEMM_F16,
        &kernels::NN_GEMM_WF16,
        &kernels::NN_GEMM_GEMV,
    ] {
        k.check_push_layout(s, &f).unwrap();
    }
    let (s, f) = nn::LayerNormPush::layout();
    kernels::NN_LAYERNORM.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::SoftmaxPush::layout();
    kernels::NN_SOFTMAX.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::EltwisePush::layout();
    kernels::NN_ELTWISE.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::Im2colPush::layout();
    kernels::NN_IM2COL.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::DepthwisePush::layout();
    kernels::NN_DEPTHWISE.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::GruPush::layout();
    kernels::NN_GRU.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::ReducePush::layout();
    kernels::NN_REDUCE.check_push_layout(s, &f).unwrap();
    let (s, f) = nn::ResizePush::layout();
    kernels::NN_RESIZE.check_push_layout(s, &f).unwrap();
    use sago_engine::nn::backward as nb;
    let (s, f) = nb::ActBwdPush::layout();
    kernels::NN_ACT_BWD.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::LayerNormBwdPush::layout();
    kernels::NN_LAYERNORM_BWD.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::LayerNormParamsBwdPush::layout();
    kernels::NN_LAYERNORM_PARAMS_BWD
        .check_push_layout(s, &f)
        .unwrap();
    let (s, f) = nb::SoftmaxBwdPush::layout();
    kernels::NN_SOFTMAX_BWD.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::GruBwdPush::layout();
    kernels::NN_GRU_BWD.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::Col2imPush::layout();
    kernels::NN_COL2IM.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::ReparamPush::layout();
    kernels::NN_REPARAM.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::ReparamBwdPush::layout();
    kernels::NN_REPARAM_BWD.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::KlPush::layout();
    kernels::NN_KL.check_push_layout(s, &f).unwrap();
    let (s, f) = nb::AxpyPush::layout();
    kernels::NN_AXPY.check_push_layout(s, &f).unwrap();
    let (s, f) = sago_engine::gold::train::ClipPush::layout();
    kernels::NN_CLIP.check_push_layout(s, &f).unwrap();
    // A wrong mirror is caught.
    assert!(kernels::SCAN_REDUCE
        .check_push_layout(size, &fields)
        .is_err());
    // Entry is read as std430 uint[8].
    assert_eq!(std::mem::size_of::<ArgsEntry>(), 32);
}

#[test]
fn reflection_reads_names_access_and_workgroup() {
    let k = &kernels::SORT_SCATTER_KEY64;
    assert_eq!(k.binding("keys_in").unwrap().access, Access::Read);
    assert_eq!(k.binding("keys_out").unwrap().access, Access::Write);
    assert_eq!(k.binding("keys_hi_out").unwrap().binding, 7);
    assert!(
        kernels::SORT_SCATTER.binding("keys_hi_in").is_none(),
        "variant without KEY64"
    );
    assert_eq!(k.local_size_spec[0], Some(0));
    assert_eq!(k.spec_constant("local_size_x").unwrap().id, 0);
    assert_eq!(kernels::SCAN_REDUCE.local_size_spec, [Some(0), None, None]);
    assert_eq!(
        kernels::SCAN_REDUCE.spec_constant("ITEMS").unwrap().default,
        16
    );
    for k in kernels::ALL {
        assert!(!k.bindings.is_empty(), "{} has no bindings", k.name);
        for b in k.bindings {
            assert!(!b.name.is_empty(), "{}: unnamed binding", k.name);
        }
    }
}

#[test]
fn bad_bindings_are_named() {
    let ctx = context();
    let buf = ctx.buffer("test.buf", 64, MemoryLocation::Device).unwrap();
    let push = DispatchArgsPush { num_entries: 0 };
    let base = || {
        Dispatch::new(&kernels::DISPATCH_ARGS)
            .groups([1, 1, 1])
            .push(&push)
            .bind("count_buf", &buf)
            .bind("entries", &buf)
            .bind("args", &buf)
    };
    let build_err = |d: Dispatch| -> Error {
        let mut rec = Recording::new();
        rec.dispatch(d);
        ctx.build(&rec).err().expect("a bad dispatch was accepted")
    };
    match build_err(base()) {
        Error::Kernel { kernel, msg } => {
            assert_eq!(kernel, "dispatch_args");
            assert!(msg.contains("counts_out"), "{msg}");
        }
        e => panic!("unexpected error {e}"),
    }
    let e = build_err(base().bind("counts_out", &buf).bind("nonsense", &buf)).to_string();
    assert!(e.contains("nonsense") && e.contains("dispatch_args"), "{e}");
    let e = build_err(base().bind("counts_out", &buf).push(&[0u32; 2])).to_string();
    assert!(e.contains("push constants are 8 bytes"), "{e}");
    let big = ctx.info().max_storage_buffer_range + 4;
    if big <= ctx.info().max_allocation_size {
        let huge = ctx
            .buffer("test.huge", big, MemoryLocation::Device)
            .unwrap();
        let e = build_err(base().bind("counts_out", &huge)).to_string();
        assert!(e.contains("maxStorageBufferRange"), "{e}");
    }
    drop(buf);
    finish(ctx);
}

#[test]
fn leaks_are_reported_by_name() {
    let ctx = context();
    let kept = ctx
        .buffer("test.leaky", 16, MemoryLocation::Device)
        .unwrap();
    match ctx.clone().close() {
        Err(Error::Leak { count, names }) => {
            assert_eq!(count, 1);
            assert!(names.contains("test.leaky"));
        }
        other => panic!("leak not reported: {other:?}"),
    }
    drop(kept);
    finish(ctx);
}

#[test]
fn perf_counters_record_labelled_dispatches() {
    let ctx = context();
    if !ctx.info().timestamps {
        eprintln!("device has no timestamps; skipping");
        return finish(ctx);
    }
    let scan = sago_engine::ops::Scan::new(&ctx, 100_000).unwrap();
    let buf = ctx
        .buffer("test.data", 400_000, MemoryLocation::Device)
        .unwrap();
    let mut rec = Recording::new();
    rec.fill(&buf, 1);
    scan.record(
        &mut rec,
        &buf.all(),
        &buf.all(),
        &sago_engine::ops::Count::Host(100_000),
        None,
    )
    .unwrap();
    let prog = ctx.build(&rec).unwrap();
    ctx.reset_perf();
    ctx.run(&prog).unwrap();
    ctx.run(&prog).unwrap();
    let perf = ctx.perf();
    let rows = perf.rows();
    let reduce = rows
        .iter()
        .find(|r| r.kernel == "scan_reduce")
        .expect("scan_reduce counted");
    assert_eq!(reduce.calls, 2);
    assert!(reduce.total_ms > 0.0);
    let share: f64 = rows.iter().map(|r| r.share).sum();
    assert!((share - 1.0).abs() < 1e-9);
    assert!(perf.table().contains("scan_downsweep"));
    assert!(perf.json()["kernels"].as_array().unwrap().len() >= 2);
    let last = prog.last_timings();
    assert_eq!(
        last.len(),
        rows.iter().map(|r| r.calls).sum::<u64>() as usize / 2
    );
    drop((prog, rec));
    drop(scan);
    drop(buf);
    finish(ctx);
}

/// CI sets SAGO_VALIDATE=1: make sure the layer really is on, so a clean run means something.
#[test]
fn validation_layer_is_on_when_asked() {
    let ctx = context();
    let asked = std::env::var("SAGO_VALIDATE")
        .map(|v| !v.is_empty() && v != "0")
        .unwrap_or(false);
    assert_eq!(ctx.validating(), asked);
    finish(ctx);
}
