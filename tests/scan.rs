//! GPU exclusive scan against the CPU reference, at awkward sizes, with host and device
//! counts, in place, and beyond one binding's range.

use rand::Rng;
use sago_engine::ops::scan::{Count, Scan};
use sago_engine::reference::scan::exclusive_scan;
use sago_engine::{Context, MemoryLocation, Recording};
use sago_tests::{context, finish, rng};

/// Runs a scan of `data` (capacity = data.len()) and returns (output, total).
fn gpu_scan(ctx: &Context, data: &[u32], count: Option<u32>, in_place: bool) -> (Vec<u32>, u32) {
    let scan = Scan::new(ctx, data.len() as u32).unwrap();
    gpu_scan_with(ctx, &scan, data, count, in_place)
}

fn gpu_scan_with(
    ctx: &Context,
    scan: &Scan,
    data: &[u32],
    count: Option<u32>,
    in_place: bool,
) -> (Vec<u32>, u32) {
    let cap = data.len() as u32;
    let src = ctx.buffer_from("test.src", data).unwrap();
    let dst = if in_place {
        src.clone()
    } else {
        let d = ctx
            .buffer("test.dst", data.len() as u64 * 4, MemoryLocation::Device)
            .unwrap();
        ctx.upload(&d, 0, &vec![0xAB; data.len() * 4]).unwrap();
        d
    };
    let total = ctx
        .buffer("test.total", 16, MemoryLocation::Device)
        .unwrap();
    let mut rec = Recording::new();
    rec.fill(&total, 0xDEAD);
    let count = match count {
        None => Count::Host(cap),
        Some(n) => {
            let cb = ctx.buffer_from("test.count", &[0u32, n]).unwrap();
            Count::Device {
                buffer: cb,
                index: 1,
            }
        }
    };
    scan.record(
        &mut rec,
        &src.slice(..cap as u64 * 4),
        &dst.slice(..cap as u64 * 4),
        &count,
        Some((&total, 2)),
    )
    .unwrap();
    let prog = ctx.build(&rec).unwrap();
    ctx.run(&prog).unwrap();
    drop(prog);
    let out = ctx.download_vec::<u32>(&dst, data.len()).unwrap();
    let t = ctx.download_vec::<u32>(&total, 4).unwrap();
    (out, t[2])
}

#[test]
fn awkward_sizes_match_reference() {
    let ctx = context();
    let b = Scan::new(&ctx, 1).unwrap().block() as usize;
    let mut r = rng(1);
    for n in [
        0usize,
        1,
        255,
        256,
        257,
        b - 1,
        b,
        b + 1,
        3 * b + 17,
        (1 << 20) + 3,
    ] {
        let data: Vec<u32> = (0..n).map(|_| r.gen_range(0..1000)).collect();
        let (want, want_total) = exclusive_scan(&data, b);
        let (got, total) = gpu_scan(&ctx, &data, None, false);
        assert_eq!(got, want, "n = {n}");
        assert_eq!(total, want_total, "total, n = {n}");
    }
    finish(ctx);
}

#[test]
fn adversarial_values() {
    let ctx = context();
    let n = (1 << 20) + 3;
    let b = Scan::new(&ctx, 1).unwrap().block() as usize;
    for (name, data) in [
        ("zeros", vec![0u32; n]),
        ("ones", vec![1u32; n]),
        ("max (wrapping)", vec![u32::MAX; n]),
        ("sorted", (0..n as u32).collect::<Vec<_>>()),
        ("reversed", (0..n as u32).rev().collect()),
    ] {
        let (want, want_total) = exclusive_scan(&data, b);
        let (got, total) = gpu_scan(&ctx, &data, None, false);
        assert!(
            got == want,
            "{name}: first mismatch at {:?}",
            got.iter().zip(&want).position(|(a, b)| a != b)
        );
        assert_eq!(total, want_total, "{name}");
    }
    finish(ctx);
}

#[test]
fn device_count_and_in_place() {
    let ctx = context();
    let b = Scan::new(&ctx, 1).unwrap().block() as usize;
    let mut r = rng(2);
    let cap = 5 * b + 3;
    let data: Vec<u32> = (0..cap).map(|_| r.gen_range(0..50)).collect();
    for count in [
        0u32,
        1,
        (b - 1) as u32,
        b as u32,
        (2 * b + 1) as u32,
        cap as u32,
        (cap + 100) as u32,
    ] {
        let used = (count as usize).min(cap);
        let (want, want_total) = exclusive_scan(&data[..used], b);
        let (got, total) = gpu_scan(&ctx, &data, Some(count), false);
        assert_eq!(&got[..used], &want[..], "count {count}");
        assert!(
            got[used..].iter().all(|&x| x == 0xABABABAB),
            "count {count}: wrote past the count"
        );
        assert_eq!(total, want_total, "count {count}");
        let (got, total) = gpu_scan(&ctx, &data, Some(count), true);
        assert_eq!(&got[..used], &want[..], "in place, count {count}");
        assert_eq!(
            &got[used..],
            &data[used..],
            "in place, count {count}: past the count"
        );
        assert_eq!(total, want_total);
    }
    finish(ctx);
}

/// 2^27 u32 = 512 MiB: more than one binding's range on lavapipe (128 MiB), so the scan
/// runs in windows. In place, to keep memory at one copy.
#[test]
fn beyond_one_binding_range() {
    let ctx = context();
    let n = 1usize << 27;
    let range = ctx.info().max_storage_buffer_range as usize;
    if n * 4 <= range {
        eprintln!("device binding range {range} holds 2^27 u32; windowing is not exercised here");
    }
    let data: Vec<u32> = (0..n as u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 28) & 7)
        .collect();
    let (got, total) = gpu_scan(&ctx, &data, None, true);
    let mut run = 0u32;
    for (i, &x) in data.iter().enumerate() {
        assert_eq!(got[i], run, "element {i}");
        run = run.wrapping_add(x);
    }
    assert_eq!(total, run);
    finish(ctx);
}

/// The GPU shape (256 × 16) and an intermediate one run on this device too, whichever shape
/// it uses by default; with several subgroups per workgroup the cross-subgroup path runs.
#[test]
fn other_shapes() {
    let ctx = context();
    let mut r = rng(3);
    for (wg, items) in [(256u32, 16u32), (64, 64), (32, 3)] {
        let b = (wg * items) as usize;
        for n in [
            0usize,
            1,
            wg as usize - 1,
            wg as usize + 1,
            b - 1,
            b,
            b + 1,
            5 * b * b / 4 + 7,
        ] {
            let data: Vec<u32> = (0..n).map(|_| r.gen_range(0..100)).collect();
            let scan = Scan::with_shape(&ctx, n as u32, wg, items).unwrap();
            let (want, want_total) = exclusive_scan(&data, b);
            let (got, total) = gpu_scan_with(&ctx, &scan, &data, None, false);
            assert_eq!(got, want, "{wg} x {items}, n = {n}");
            assert_eq!(total, want_total, "{wg} x {items}, n = {n}");
            let (got, total) = gpu_scan_with(&ctx, &scan, &data, Some(n as u32 / 3), true);
            let used = n / 3;
            let (want, want_total) = exclusive_scan(&data[..used], b);
            assert_eq!(
                &got[..used],
                &want[..],
                "{wg} x {items}, device count {used}"
            );
            assert_eq!(total, want_total);
        }
    }
    assert!(
        Scan::with_shape(&ctx, 10, 256, 17).is_err(),
        "block over SCAN_MAX_BLOCK accepted"
    );
    finish(ctx);
}
