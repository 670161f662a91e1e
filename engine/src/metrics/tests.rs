//! Checks against the scikit-learn / scipy reference table and property tests.

use serde_json::Value;

use super::*;

const REFERENCE: &str = include_str!("reference_values.json");

/// The integer generator shared with `tools/gen_metric_refs.py`.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64()
        .unwrap_or_else(|| panic!("reference field {k} in {v}"))
}

/// Expands a labeling spec of the reference table (see the generator's docstring).
fn labels(spec: &Value) -> Vec<u32> {
    if let Some(list) = spec.as_array() {
        return list.iter().map(|x| x.as_u64().unwrap() as u32).collect();
    }
    let (kind, p) = spec.as_object().unwrap().iter().next().unwrap();
    match kind.as_str() {
        "random" => {
            let mut g = SplitMix64(u(p, "seed"));
            let k = u(p, "k");
            (0..u(p, "n")).map(|_| (g.next() % k) as u32).collect()
        }
        "rects" => {
            let mut g = SplitMix64(u(p, "seed"));
            let (w, h) = (u(p, "w"), u(p, "h"));
            let mut img = vec![0u32; (w * h) as usize];
            for r in 1..=u(p, "k") {
                let x0 = g.next() % w;
                let y0 = g.next() % h;
                let rw = 1 + g.next() % (w / 2).max(1);
                let rh = 1 + g.next() % (h / 2).max(1);
                for y in y0..(y0 + rh).min(h) {
                    for x in x0..(x0 + rw).min(w) {
                        img[(y * w + x) as usize] = r as u32;
                    }
                }
            }
            img
        }
        "noisy" => {
            let mut base = labels(&p["base"]);
            let mut g = SplitMix64(u(p, "seed"));
            let (permille, k) = (u(p, "permille"), u(p, "k"));
            for v in base.iter_mut() {
                if g.next() % 1000 < permille {
                    *v = (g.next() % k) as u32;
                }
            }
            base
        }
        other => panic!("unknown labeling spec {other}"),
    }
}

fn image(spec: &Value) -> Vec<f64> {
    let (kind, p) = spec.as_object().unwrap().iter().next().unwrap();
    match kind.as_str() {
        "image" => {
            let mut g = SplitMix64(u(p, "seed"));
            (0..u(p, "len")).map(|_| g.unit()).collect()
        }
        "noisy_image" => {
            let base = image(&p["base"]);
            let mut g = SplitMix64(u(p, "seed"));
            let amp = p["amp"].as_f64().unwrap();
            base.iter()
                .map(|&x| (x + (g.unit() - 0.5) * amp).clamp(0.0, 1.0))
                .collect()
        }
        other => panic!("unknown image spec {other}"),
    }
}

fn reference() -> Value {
    serde_json::from_str(REFERENCE).expect("reference_values.json parses")
}

fn close(name: &str, what: &str, got: f64, want: f64) {
    assert!(
        (got - want).abs() <= REFERENCE_TOLERANCE,
        "{name}: {what} = {got:.17}, scikit-learn/scipy give {want:.17} (diff {:e})",
        (got - want).abs()
    );
}

const METHODS: [(AverageMethod, &str); 4] = [
    (AverageMethod::Arithmetic, "arithmetic"),
    (AverageMethod::Max, "max"),
    (AverageMethod::Min, "min"),
    (AverageMethod::Geometric, "geometric"),
];

#[test]
fn cluster_scores_match_sklearn() {
    let r = reference();
    let cases = r["clusters"].as_array().unwrap();
    assert!(
        cases.len() >= 300,
        "the table holds {} labelings",
        cases.len()
    );
    let mut skipped = 0;
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let a = labels(&case["a"]);
        let b = labels(&case["b"]);
        let t = Contingency::from_labels(&a, &b).unwrap();
        close(
            name,
            "ARI",
            adjusted_rand_index(&t),
            case["ari"].as_f64().unwrap(),
        );
        close(
            name,
            "EMI",
            expected_mutual_info(&t),
            case["emi"].as_f64().unwrap(),
        );
        if let Some(mi) = case["mi"].as_f64() {
            close(name, "MI", mutual_info(&t), mi);
        }
        close(
            name,
            "H(a)",
            entropy(t.row_sums()),
            case["h_a"].as_f64().unwrap(),
        );
        close(
            name,
            "H(b)",
            entropy(t.col_sums()),
            case["h_b"].as_f64().unwrap(),
        );
        let emi = expected_mutual_info(&t);
        let (ha, hb) = (entropy(t.row_sums()), entropy(t.col_sums()));
        for (m, key) in METHODS {
            let want = case[format!("ami_{key}")].as_f64().unwrap();
            // Where the normaliser equals the EMI to rounding (e.g. both labelings all
            // singletons) scikit-learn divides rounding noise by machine epsilon; the value
            // is then not a property of the labelings but of one summation order.
            let norm = m.average(ha, hb);
            let degenerate =
                t.row_sums().len() > 1 && t.col_sums().len() > 1 && (norm - emi).abs() < 1e-12;
            if degenerate {
                skipped += 1;
            } else {
                close(
                    name,
                    &format!("AMI {key}"),
                    adjusted_mutual_info(&t, m),
                    want,
                );
            }
            let want = case[format!("nmi_{key}")].as_f64().unwrap();
            close(
                name,
                &format!("NMI {key}"),
                normalized_mutual_info(&t, m),
                want,
            );
        }
        let got = segmentation::miou(&a, &b, 0).unwrap();
        match case["miou"].as_f64() {
            Some(want) => close(name, "mIoU", got.unwrap(), want),
            None => assert_eq!(got, None, "{name}: mIoU without objects"),
        }
    }
    // Only the few all-singleton labelings of the table (3 labelings × 4 methods, and a couple
    // where one method's normaliser meets the EMI) are degenerate.
    assert!(skipped <= 16, "{skipped} AMI values skipped as degenerate");
}

#[test]
fn assignments_match_scipy() {
    let r = reference();
    for (k, case) in r["assignments"].as_array().unwrap().iter().enumerate() {
        let rows = u(case, "rows") as usize;
        let cols = u(case, "cols") as usize;
        let w: Vec<f64> = case["weights"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let a = max_weight_assignment(&w, rows, cols);
        close(
            &format!("assignment {k}"),
            "total",
            a.total,
            case["best"].as_f64().unwrap(),
        );
    }
}

#[test]
fn identification_accuracy_matches_scipy() {
    let r = reference();
    for (k, case) in r["identification"].as_array().unwrap().iter().enumerate() {
        let classes = u(case, "classes") as usize;
        let codes = u(case, "codes") as usize;
        let m: Vec<u64> = case["counts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap())
            .collect();
        let got = identification_accuracy(&m, classes, codes);
        match case["accuracy"].as_f64() {
            Some(want) => close(&format!("confusion {k}"), "accuracy", got.unwrap(), want),
            None => assert_eq!(got, None),
        }
    }
}

#[test]
fn psnr_and_ssim_match_scipy() {
    let r = reference();
    for case in r["images"].as_array().unwrap() {
        let (w, h, c) = (
            u(case, "w") as usize,
            u(case, "h") as usize,
            u(case, "c") as usize,
        );
        let name = format!("image {w}x{h}x{c}");
        let a = image(&case["a"]);
        let b = image(&case["b"]);
        let p = psnr(&a, &b).unwrap();
        match case["psnr"].as_f64() {
            Some(want) => close(&name, "PSNR", p, want),
            None => assert_eq!(p, f64::INFINITY),
        }
        close(
            &name,
            "SSIM",
            ssim(&a, &b, w, h, c).unwrap(),
            case["ssim"].as_f64().unwrap(),
        );
    }
}

/// The reference table's contingency of a labeling rebuilt from its dense counts gives the
/// same NMI (what the cross-scene confusion relies on).
#[test]
fn tables_from_counts_equal_tables_from_labels() {
    let r = reference();
    for case in r["clusters"].as_array().unwrap().iter().take(120) {
        let a = labels(&case["a"]);
        let b = labels(&case["b"]);
        let t = Contingency::from_labels(&a, &b).unwrap();
        let d = t.dense();
        let u = Contingency::from_counts(t.row_sums().len(), t.col_sums().len(), &d).unwrap();
        assert_eq!(t.cells(), u.cells());
        let want = case["nmi_arithmetic"].as_f64().unwrap();
        close(
            case["name"].as_str().unwrap(),
            "NMI from counts",
            normalized_mutual_info(&u, AverageMethod::Arithmetic),
            want,
        );
    }
}

fn random_labels(g: &mut SplitMix64, n: usize, k: u64) -> Vec<u32> {
    (0..n).map(|_| (g.next() % k) as u32).collect()
}

#[test]
fn permutation_invariance() {
    let mut g = SplitMix64(11);
    for _ in 0..50 {
        let n = 1 + (g.next() % 400) as usize;
        let a = random_labels(&mut g, n, 6);
        let b: Vec<u32> = a
            .iter()
            .map(|&x| {
                if g.next() & 3 == 0 {
                    (g.next() % 7) as u32
                } else {
                    x
                }
            })
            .collect();
        // Relabel each side by a random injective map onto large values.
        let perm_a: Vec<u32> = (0..6).map(|i| 1000 + 37 * ((i * 5 + 3) % 6)).collect();
        let perm_b: Vec<u32> = (0..7).map(|i| 60_000 - 11 * ((i * 3 + 1) % 7)).collect();
        let a2: Vec<u32> = a.iter().map(|&x| perm_a[x as usize]).collect();
        let b2: Vec<u32> = b.iter().map(|&x| perm_b[x as usize]).collect();
        let (t1, t2) = (
            Contingency::from_labels(&a, &b).unwrap(),
            Contingency::from_labels(&a2, &b2).unwrap(),
        );
        assert_eq!(adjusted_rand_index(&t1), adjusted_rand_index(&t2));
        let d = (adjusted_mutual_info(&t1, AverageMethod::Arithmetic)
            - adjusted_mutual_info(&t2, AverageMethod::Arithmetic))
        .abs();
        assert!(d < 1e-12, "AMI changed by {d} under relabelling");
        // Swapping the two labelings leaves the symmetric scores unchanged.
        let t3 = Contingency::from_labels(&b, &a).unwrap();
        assert!((adjusted_rand_index(&t1) - adjusted_rand_index(&t3)).abs() < 1e-12);
        let d = (adjusted_mutual_info(&t1, AverageMethod::Max)
            - adjusted_mutual_info(&t3, AverageMethod::Max))
        .abs();
        assert!(d < 1e-12);
        // mIoU does not depend on the prediction's label values (the GT's background must
        // stay 0, so only the prediction is relabelled).
        let m1 = segmentation::miou(&a, &b, 0).unwrap();
        let m2 = segmentation::miou(&a, &b2, 0).unwrap();
        assert_eq!(m1.is_some(), m2.is_some());
        if let (Some(x), Some(y)) = (m1, m2) {
            assert!((x - y).abs() < 1e-12);
        }
    }
}

#[test]
fn identical_partitions_score_one() {
    let mut g = SplitMix64(5);
    for k in [1u64, 2, 5, 30] {
        let a = random_labels(&mut g, 500, k);
        let b: Vec<u16> = a.iter().map(|&x| (x * 3 + 7) as u16).collect();
        let m = label_metrics(&a, &b, &LabelOptions::default()).unwrap();
        assert_eq!(m.ari_a, 1.0);
        assert!((m.ami_a - 1.0).abs() < 1e-12, "AMI {}", m.ami_a);
        assert!((nmi(&a, &b, AverageMethod::Arithmetic).unwrap() - 1.0).abs() < 1e-12);
        if k > 1 {
            assert_eq!(m.fg_ari, Some(1.0));
            assert!((m.fg_ami.unwrap() - 1.0).abs() < 1e-12);
            assert!((m.miou.unwrap() - 1.0).abs() < 1e-12);
        }
    }
}

#[test]
fn independent_random_labelings_score_near_zero() {
    let mut g = SplitMix64(99);
    let n = 128 * 128;
    for k in [2u64, 7, 11] {
        let a = random_labels(&mut g, n, k);
        let b = random_labels(&mut g, n, k);
        let m = label_metrics(&a, &b, &LabelOptions::default()).unwrap();
        assert!(m.ari_a.abs() < 2e-3, "ARI {}", m.ari_a);
        assert!(m.ami_a.abs() < 2e-3, "AMI {}", m.ami_a);
        assert!(m.fg_ari.unwrap().abs() < 3e-3);
        assert!(m.fg_ami.unwrap().abs() < 3e-3);
    }
}

#[test]
fn sklearn_edge_cases() {
    let e: [u32; 0] = [];
    assert_eq!(ari(&e, &e).unwrap(), 1.0);
    assert_eq!(ami(&e, &e, AverageMethod::Arithmetic).unwrap(), 1.0);
    // One cluster on both sides: identical partitions.
    assert_eq!(ari(&[3u32; 9], &[1u32; 9]).unwrap(), 1.0);
    assert_eq!(
        ami(&[3u32; 9], &[1u32; 9], AverageMethod::Arithmetic).unwrap(),
        1.0
    );
    // One cluster against a split: ARI 0 and AMI 0.
    assert_eq!(ari(&[1u32; 6], &[0u32, 0, 0, 1, 1, 1]).unwrap(), 0.0);
    assert_eq!(
        ami(
            &[1u32; 6],
            &[0u32, 0, 0, 1, 1, 1],
            AverageMethod::Arithmetic
        )
        .unwrap(),
        0.0
    );
    assert!(ari(&[0u32, 1], &[0u32, 0, 1]).is_err());
}

#[test]
fn empty_foreground_is_undefined_not_zero() {
    let gt = [0u16; 64];
    let pred: Vec<u8> = (0..64).map(|i| (i % 3) as u8).collect();
    let m = label_metrics(&gt, &pred, &LabelOptions::default()).unwrap();
    assert_eq!(m.fg_ari, None);
    assert_eq!(m.fg_ami, None);
    assert_eq!(m.miou, None);
    assert!(m.ari_a.is_finite() && m.ami_a.is_finite());
    let json = serde_json::to_string(&m).unwrap();
    assert!(json.contains("\"fg_ari\":null"), "{json}");
    assert!(label_metrics::<u8, u8>(&[], &[], &LabelOptions::default()).is_err());
}

#[test]
fn fg_scores_ignore_background_pixels() {
    // Two objects predicted perfectly; the background is split into random segments. FG
    // scores see only object pixels and stay at 1, the all-pixel ones drop.
    let mut g = SplitMix64(3);
    let gt: Vec<u32> = (0..1000)
        .map(|i| {
            if i < 300 {
                1
            } else if i < 600 {
                2
            } else {
                0
            }
        })
        .collect();
    let pred: Vec<u32> = gt
        .iter()
        .map(|&x| {
            if x == 0 {
                10 + (g.next() % 4) as u32
            } else {
                x
            }
        })
        .collect();
    let m = label_metrics(&gt, &pred, &LabelOptions::default()).unwrap();
    assert_eq!(m.fg_ari, Some(1.0));
    assert!((m.fg_ami.unwrap() - 1.0).abs() < 1e-12);
    assert!(m.ari_a < 0.9 && m.ami_a < 0.9);
    assert!((m.miou.unwrap() - 1.0).abs() < 1e-12);
}

#[test]
fn miou_counts_unmatched_objects_as_zero() {
    // Three objects, a single predicted segment covering all of them exactly once.
    let gt = [1u32, 1, 2, 2, 3, 3];
    let pred = [5u32; 6];
    // The segment can match only one object: IoU 2/6, the others 0.
    let got = miou(&gt, &pred, 0).unwrap().unwrap();
    assert!((got - (2.0 / 6.0) / 3.0).abs() < 1e-15);
}

#[test]
fn ssim_and_psnr_basics() {
    let mut g = SplitMix64(17);
    let a: Vec<f32> = (0..16 * 16 * 3).map(|_| g.unit() as f32).collect();
    assert_eq!(psnr(&a, &a).unwrap(), f64::INFINITY);
    assert!((ssim(&a, &a, 16, 16, 3).unwrap() - 1.0).abs() < 1e-12);
    let b: Vec<f32> = a.iter().map(|x| (x + 0.1).min(1.0)).collect();
    assert!(ssim(&a, &b, 16, 16, 3).unwrap() < 1.0);
    assert!(ssim(&a, &b, 16, 15, 3).is_err());
    let a8: Vec<u8> = vec![0, 255];
    let b8: Vec<u8> = vec![0, 0];
    // MSE 0.5 → 10 log10(2).
    assert!((psnr(&a8, &b8).unwrap() - 10.0 * 2f64.log10()).abs() < 1e-12);
    let k = image::ssim_kernel();
    assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-15);
}

#[test]
fn identification_tally_matches_objects_then_classes() {
    // View 1: objects 1 (class 0) and 2 (class 1) predicted by slots 4 and 5.
    // View 2: object 1 (class 1 there) predicted by slot 4; object 2 (class 0) not found.
    let gt1 = [0u32, 1, 1, 2, 2, 0];
    let s1 = [0u32, 4, 4, 5, 5, 0];
    let gt2 = [1u32, 1, 2, 0, 0, 0];
    let s2 = [5u32, 5, 0, 0, 0, 0];
    let code = |slot: u32| match slot {
        4 => Some(7),
        5 => Some(8),
        _ => None,
    };
    let mut t = IdentificationTally::new();
    t.add_view(&gt1, &s1, 0, |o| Some(o - 1), code).unwrap();
    t.add_view(&gt2, &s2, 0, |o| Some(2 - o), code).unwrap();
    assert_eq!(t.objects(), 4);
    // Votes: (0,7), (1,8), (1,8); object 2 of view 2 has IoU 0 with the background slot 0
    // chosen by the matching → (0, none). Best matching: 0→7, 1→8 → 3 of 4.
    assert_eq!(t.accuracy(), Some(0.75));
}

#[test]
fn identity_confusion_scores() {
    let mut c = IdentityConfusion::new();
    // Class 0 → mostly code 3; class 1 → code 5; class 2 shares code 3.
    c.add(0, 3, 80);
    c.add(0, 5, 20);
    c.add(1, 5, 100);
    c.add(2, 3, 50);
    let s = c.scores().unwrap();
    assert_eq!(s.pixels, 250);
    // Codes: 3 → max(80, 50) = 80, 5 → 100: purity 180/250.
    assert!((s.purity - 180.0 / 250.0).abs() < 1e-15);
    // Classes: 80 + 100 + 50.
    assert!((s.inverse_purity - 230.0 / 250.0).abs() < 1e-15);
    assert!((s.matched_accuracy - 180.0 / 250.0).abs() < 1e-15);
    let want = nmi(
        &[vec![0u32; 100], vec![1; 100], vec![2; 50]].concat(),
        &[vec![3u32; 80], vec![5; 20], vec![5; 100], vec![3; 50]].concat(),
        AverageMethod::Arithmetic,
    )
    .unwrap();
    assert!((s.nmi - want).abs() < 1e-15);
    let m = c.class_to_code();
    assert_eq!(m.get(&0), Some(&3));
    assert_eq!(m.get(&1), Some(&5));
    assert_eq!(m.get(&2), None);
    assert!(IdentityConfusion::new().scores().is_none());
}

#[test]
fn mean_std_skips_undefined() {
    let s = mean_std([Some(1.0), None, Some(3.0), Some(f64::NAN)]).unwrap();
    assert_eq!((s.mean, s.std, s.count), (2.0, 1.0, 2));
    assert!(mean_std([None, None]).is_none());
}

#[test]
fn run_record_round_trips_with_missing_fields() {
    let r: SceneRecord = serde_json::from_str(
        r#"{"scene":"s0","psnr":30.5,"fg_ari":null,
        "instance_classes":{"1":4}}"#,
    )
    .unwrap();
    assert_eq!(r.scene, "s0");
    assert_eq!(r.psnr, Some(30.5));
    assert_eq!(r.fg_ari, None);
    assert_eq!(r.class_of(1), Some(4));
    assert_eq!(r.class_of(2), None);
    let back: SceneRecord = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
    assert_eq!(back, r);
}

#[test]
fn contingency_paths_agree() {
    // Large label values take the sorted-index path, small ones the lookup table; both must
    // give the same table up to the label values.
    let mut g = SplitMix64(23);
    let a = random_labels(&mut g, 3000, 9);
    let b = random_labels(&mut g, 3000, 5);
    let big_a: Vec<u32> = a.iter().map(|&x| u32::MAX - 1000 * x).collect();
    let big_b: Vec<u32> = b.iter().map(|&x| (1 << 24) + x).collect();
    let small = Contingency::from_labels(&a, &b).unwrap();
    let big = Contingency::from_labels(&big_a, &big_b).unwrap();
    // u32::MAX - 1000 x reverses the order of the rows.
    let mut rows_small = small.dense();
    let cols = small.col_sums().len();
    let rows: Vec<Vec<u64>> = rows_small.chunks(cols).rev().map(|r| r.to_vec()).collect();
    rows_small = rows.concat();
    assert_eq!(big.dense(), rows_small);
    assert_eq!(adjusted_rand_index(&small), adjusted_rand_index(&big));
    assert!((mutual_info(&small) - mutual_info(&big)).abs() < 1e-15);

    // More than DENSE_LIMIT cells (all singletons on both sides) take the hash-map path.
    let n = 2100u32;
    let x: Vec<u32> = (0..n).collect();
    // A permutation of 0..n (11 is coprime to 2100).
    let y: Vec<u32> = (0..n).map(|i| (i * 11 + 3) % n).collect();
    let t = Contingency::from_labels(&x, &y).unwrap();
    assert_eq!(t.cells().len(), n as usize);
    assert!(t.cells().windows(2).all(|w| w[0] < w[1]), "cells sorted");
    assert_eq!(adjusted_rand_index(&t), 1.0);
    assert!((mutual_info(&t) - (n as f64).ln()).abs() < 1e-12);
}

#[test]
fn foreground_restriction_equals_counting_foreground_only() {
    let mut g = SplitMix64(31);
    for _ in 0..20 {
        let a = random_labels(&mut g, 700, 5);
        let b = random_labels(&mut g, 700, 6);
        let restricted = Contingency::from_labels(&a, &b)
            .unwrap()
            .restrict_rows(|l| l != 0);
        let counted = Contingency::from_labels_where(&a, &b, |l| l != 0).unwrap();
        assert_eq!(restricted, counted);
    }
}
