//! GPU radix sort against the CPU reference: awkward sizes, adversarial keys, 32- and
//! 64-bit keys with partial key bits, device counts, several subgroups per workgroup.

use rand::Rng;
use sago_engine::ops::sort::{RadixSort, Ranking, SortBuffers, SortConfig};
use sago_engine::ops::Count;
use sago_engine::reference::sort::{radix_sort, Pairs};
use sago_engine::{Context, Recording};
use sago_tests::{context, finish, rng};

struct Case<'a> {
    keys: &'a [u32],
    hi: Option<&'a [u32]>,
    key_bits: u32,
    /// Device count (≤ capacity = keys.len()) instead of a host count.
    device_count: Option<u32>,
    cfg: Option<SortConfig>,
}

fn gpu_sort(ctx: &Context, c: &Case) -> Pairs {
    let n = c.keys.len();
    let cfg = c.cfg.unwrap_or(SortConfig::for_device(ctx));
    let sort = RadixSort::with_config(ctx, n as u32, c.hi.is_some(), cfg).unwrap();
    let values: Vec<u32> = (0..n as u32).collect();
    // Zero-length buffers are not allowed; keep one word.
    let pad = |v: &[u32]| if v.is_empty() { vec![0] } else { v.to_vec() };
    let keys = ctx.buffer_from("test.keys", &pad(c.keys)).unwrap();
    let vals = ctx.buffer_from("test.values", &pad(&values)).unwrap();
    let hi =
        c.hi.map(|h| ctx.buffer_from("test.keys_hi", &pad(h)).unwrap());
    let count = match c.device_count {
        None => Count::Host(n as u32),
        Some(k) => Count::Device {
            buffer: ctx.buffer_from("test.count", &[7u32, 7, k]).unwrap(),
            index: 2,
        },
    };
    let mut rec = Recording::new();
    sort.record(
        &mut rec,
        &SortBuffers {
            keys: &keys,
            keys_hi: hi.as_ref(),
            values: &vals,
        },
        &count,
        c.key_bits,
    )
    .unwrap();
    let prog = ctx.build(&rec).unwrap();
    ctx.run(&prog).unwrap();
    drop(prog);
    Pairs {
        keys: ctx.download_vec(&keys, n).unwrap(),
        keys_hi: hi.as_ref().map(|h| ctx.download_vec(h, n).unwrap()),
        values: ctx.download_vec(&vals, n).unwrap(),
    }
}

fn reference(c: &Case) -> Pairs {
    let n = c.keys.len();
    let used = c.device_count.map(|k| (k as usize).min(n)).unwrap_or(n);
    let p = Pairs {
        keys: c.keys[..used].to_vec(),
        keys_hi: c.hi.map(|h| h[..used].to_vec()),
        values: (0..used as u32).collect(),
    };
    let mut s = radix_sort(&p, c.key_bits, 4096);
    // Pairs past the count stay where they were.
    s.keys.extend_from_slice(&c.keys[used..]);
    if let (Some(sh), Some(h)) = (&mut s.keys_hi, c.hi) {
        sh.extend_from_slice(&h[used..]);
    }
    s.values.extend(used as u32..n as u32);
    s
}

fn check(ctx: &Context, what: &str, c: &Case) {
    let got = gpu_sort(ctx, c);
    let want = reference(c);
    if got != want {
        let first = got
            .values
            .iter()
            .zip(&want.values)
            .position(|(a, b)| a != b);
        panic!(
            "{what}: n = {}, key_bits = {}: first differing value at {first:?}",
            c.keys.len(),
            c.key_bits
        );
    }
}

fn sizes(ctx: &Context) -> Vec<usize> {
    let sg = ctx.info().subgroup_size as usize;
    let block = SortConfig::for_device(ctx).block_keys as usize;
    vec![
        0,
        1,
        sg - 1,
        sg,
        sg + 1,
        block - 1,
        block,
        block + 1,
        (1 << 20) + 3,
    ]
}

#[test]
fn keys32_awkward_sizes() {
    let ctx = context();
    let mut r = rng(11);
    for n in sizes(&ctx) {
        let keys: Vec<u32> = (0..n).map(|_| r.gen()).collect();
        check(
            &ctx,
            "random 32-bit",
            &Case {
                keys: &keys,
                hi: None,
                key_bits: 32,
                device_count: None,
                cfg: None,
            },
        );
    }
    finish(ctx);
}

#[test]
fn keys32_adversarial() {
    let ctx = context();
    let n = (1 << 20) + 3;
    let mut r = rng(12);
    let few: Vec<u32> = (0..n)
        .map(|_| [0, 1, u32::MAX][r.gen_range(0..3)])
        .collect();
    let sets: Vec<(&str, Vec<u32>)> = vec![
        ("all equal", vec![42; n]),
        ("sorted", (0..n as u32).collect()),
        ("reversed", (0..n as u32).rev().collect()),
        ("all max", vec![u32::MAX; n]),
        ("0 / 1 / max", few),
    ];
    for (name, keys) in &sets {
        check(
            &ctx,
            name,
            &Case {
                keys,
                hi: None,
                key_bits: 32,
                device_count: None,
                cfg: None,
            },
        );
    }
    finish(ctx);
}

/// Partial key bits: higher bits must be ignored, and pairs equal in the sorted bits keep
/// their input order (stability).
#[test]
fn partial_key_bits_are_stable() {
    let ctx = context();
    let mut r = rng(13);
    let n = 100_003;
    let keys: Vec<u32> = (0..n).map(|_| r.gen()).collect();
    for bits in [1, 7, 8, 9, 13, 16, 31] {
        check(
            &ctx,
            "partial bits",
            &Case {
                keys: &keys,
                hi: None,
                key_bits: bits,
                device_count: None,
                cfg: None,
            },
        );
    }
    finish(ctx);
}

#[test]
fn keys64() {
    let ctx = context();
    let mut r = rng(14);
    for n in sizes(&ctx) {
        let keys: Vec<u32> = (0..n).map(|_| r.gen()).collect();
        // Tile ids in the high word, as the rasterizer's 32 + 13-bit keys.
        let hi: Vec<u32> = (0..n).map(|_| r.gen_range(0..8160)).collect();
        check(
            &ctx,
            "64-bit, 45 bits",
            &Case {
                keys: &keys,
                hi: Some(&hi),
                key_bits: 45,
                device_count: None,
                cfg: None,
            },
        );
    }
    let n = 50_001;
    let keys: Vec<u32> = (0..n).map(|_| r.gen()).collect();
    let hi: Vec<u32> = (0..n).map(|_| r.gen()).collect();
    check(
        &ctx,
        "64-bit, all bits",
        &Case {
            keys: &keys,
            hi: Some(&hi),
            key_bits: 64,
            device_count: None,
            cfg: None,
        },
    );
    let max = vec![u32::MAX; n];
    check(
        &ctx,
        "64-bit, all max",
        &Case {
            keys: &max,
            hi: Some(&max),
            key_bits: 64,
            device_count: None,
            cfg: None,
        },
    );
    finish(ctx);
}

#[test]
fn device_count() {
    let ctx = context();
    let mut r = rng(15);
    let n = 3 * 4096 + 5;
    let keys: Vec<u32> = (0..n).map(|_| r.gen()).collect();
    let hi: Vec<u32> = (0..n).map(|_| r.gen_range(0..100)).collect();
    for k in [0u32, 1, 4095, 4097, n as u32, n as u32 + 9] {
        check(
            &ctx,
            "device count",
            &Case {
                keys: &keys,
                hi: None,
                key_bits: 32,
                device_count: Some(k),
                cfg: None,
            },
        );
        check(
            &ctx,
            "device count, 64-bit",
            &Case {
                keys: &keys,
                hi: Some(&hi),
                key_bits: 39,
                device_count: Some(k),
                cfg: None,
            },
        );
    }
    finish(ctx);
}

/// Workgroups of several subgroups take the counting pre-pass of sort_scatter; odd block
/// sizes leave partial slices.
#[test]
fn several_subgroups_per_workgroup() {
    let ctx = context();
    let mut r = rng(16);
    let n = 200_001;
    let keys: Vec<u32> = (0..n).map(|_| r.gen_range(0..1000)).collect();
    for (spw, block) in [(2, 1000), (4, 4096), (8, 777)] {
        let cfg = SortConfig {
            block_keys: block,
            subgroups_per_group: spw,
            ranking: Ranking::Ballot,
        };
        if ctx.info().subgroup_size * spw > ctx.info().max_workgroup_invocations {
            continue;
        }
        check(
            &ctx,
            "several subgroups",
            &Case {
                keys: &keys,
                hi: None,
                key_bits: 32,
                device_count: None,
                cfg: Some(cfg),
            },
        );
    }
    finish(ctx);
}

/// The ballot ranking (the GPU default) on this device, one subgroup per workgroup, and the
/// lane-counter ranking (the CPU default) with small odd blocks and two subgroups' worth of
/// lanes; whichever is not this device's default is exercised here.
#[test]
fn both_rankings() {
    let ctx = context();
    let mut r = rng(17);
    let sg = ctx.info().subgroup_size as usize;
    let cfgs = [
        SortConfig {
            block_keys: 1024,
            subgroups_per_group: 1,
            ranking: Ranking::Ballot,
        },
        SortConfig {
            block_keys: 333,
            subgroups_per_group: 1,
            ranking: Ranking::LaneCounters,
        },
        SortConfig {
            block_keys: 5000,
            subgroups_per_group: 2,
            ranking: Ranking::LaneCounters,
        },
    ];
    for cfg in cfgs {
        if cfg.ranking == Ranking::LaneCounters && sg as u32 * cfg.subgroups_per_group > 16 {
            continue;
        }
        for n in [0usize, 1, sg - 1, sg, sg + 1, 1023, 1024, 1025, 100_003] {
            let keys: Vec<u32> = (0..n).map(|_| r.gen()).collect();
            let hi: Vec<u32> = (0..n).map(|_| r.gen_range(0..5000)).collect();
            let what = format!("{cfg:?}");
            check(
                &ctx,
                &what,
                &Case {
                    keys: &keys,
                    hi: None,
                    key_bits: 32,
                    device_count: None,
                    cfg: Some(cfg),
                },
            );
            check(
                &ctx,
                &what,
                &Case {
                    keys: &keys,
                    hi: Some(&hi),
                    key_bits: 45,
                    device_count: None,
                    cfg: Some(cfg),
                },
            );
            check(
                &ctx,
                &what,
                &Case {
                    keys: &keys,
                    hi: None,
                    key_bits: 32,
                    device_count: Some(n as u32 / 2),
                    cfg: Some(cfg),
                },
            );
        }
    }
    finish(ctx);
}

/// The `bandwidth` kernel that `sago-bench sort` measures its ceilings with moves exactly
/// the words its CPU twin does, in every pattern, at awkward sizes.
#[test]
fn bandwidth_patterns_match_reference() {
    use rand::seq::SliceRandom;
    use sago_engine::ops::bandwidth::{record_move, Pattern};
    use sago_engine::reference::bandwidth::move_words;
    let ctx = context();
    let mut r = rng(29);
    for n in [0usize, 1, 2, 4, 255, 256, 257, 100_004] {
        let src: Vec<u32> = (0..n).map(|_| r.gen()).collect();
        let mut idx: Vec<u32> = (0..n as u32).collect();
        idx.shuffle(&mut r);
        let pad = |v: &[u32]| if v.is_empty() { vec![0] } else { v.to_vec() };
        let src_b = ctx.buffer_from("test.src", &pad(&src)).unwrap();
        let idx_b = ctx.buffer_from("test.idx", &pad(&idx)).unwrap();
        for p in Pattern::ALL {
            if n % p.words_per_invocation() as usize != 0
                || (p == Pattern::U64 && !ctx.info().shader_int64)
            {
                continue;
            }
            let dst = ctx
                .buffer_from("test.dst", &pad(&vec![u32::MAX; n]))
                .unwrap();
            let mut rec = Recording::new();
            record_move(&mut rec, p, &src_b, &dst, Some(&idx_b), n as u32).unwrap();
            let prog = ctx.build(&rec).unwrap();
            ctx.run(&prog).unwrap();
            let got: Vec<u32> = ctx.download_vec(&dst, n).unwrap();
            assert_eq!(got, move_words(p, &src, &idx), "{} of {n} words", p.name());
        }
    }
    // A move larger than its buffers is refused, not run.
    let small = ctx.buffer_from("test.small", &[0u32; 4]).unwrap();
    let mut rec = Recording::new();
    let err = record_move(&mut rec, Pattern::Copy, &small, &small, None, 5).unwrap_err();
    assert!(err.to_string().contains("16 bytes"), "{err}");
    drop(small);
    finish(ctx);
}
