//! CPU twin of the radix sort: per 8-bit digit, `sort_histogram` (digit-major table of
//! per-block counts), the scan of that table, and `sort_scatter` (stable placement).

use super::scan::exclusive_scan;

/// Pairs as the device holds them: low key words, optional high words, values.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pairs {
    pub keys: Vec<u32>,
    pub keys_hi: Option<Vec<u32>>,
    pub values: Vec<u32>,
}

fn digit(p: &Pairs, i: usize, shift: u32, bits: u32) -> usize {
    let word = if shift < 32 {
        p.keys[i]
    } else {
        p.keys_hi.as_ref().map(|h| h[i]).unwrap_or(0)
    };
    ((word >> (shift & 31)) & ((1u32 << bits) - 1)) as usize
}

/// `sort_histogram`: hist[digit * num_blocks + block].
pub fn histogram(p: &Pairs, shift: u32, bits: u32, block_keys: usize) -> Vec<u32> {
    let n = p.keys.len();
    let nb = n.div_ceil(block_keys);
    let mut hist = vec![0u32; 256 * nb];
    for i in 0..n {
        hist[digit(p, i, shift, bits) * nb + i / block_keys] += 1;
    }
    hist
}

/// `sort_scatter`: every pair to offsets[digit * num_blocks + block] + its rank among the
/// block's earlier pairs with the same digit.
pub fn scatter(p: &Pairs, offsets: &[u32], shift: u32, bits: u32, block_keys: usize) -> Pairs {
    let n = p.keys.len();
    let nb = n.div_ceil(block_keys);
    let mut out = Pairs {
        keys: vec![0; n],
        keys_hi: p.keys_hi.as_ref().map(|_| vec![0; n]),
        values: vec![0; n],
    };
    for b in 0..nb {
        let mut counter: Vec<u32> = (0..256).map(|d| offsets[d * nb + b]).collect();
        for i in b * block_keys..((b + 1) * block_keys).min(n) {
            let d = digit(p, i, shift, bits);
            let dst = counter[d] as usize;
            counter[d] += 1;
            out.keys[dst] = p.keys[i];
            out.values[dst] = p.values[i];
            if let (Some(h), Some(oh)) = (&p.keys_hi, &mut out.keys_hi) {
                oh[dst] = h[i];
            }
        }
    }
    out
}

/// Stable sort of the pairs by their low `key_bits` key bits, pass by pass.
pub fn radix_sort(p: &Pairs, key_bits: u32, block_keys: usize) -> Pairs {
    let mut cur = p.clone();
    let mut shift = 0;
    while shift < key_bits {
        let bits = (key_bits - shift).min(8);
        let hist = histogram(&cur, shift, bits, block_keys);
        let (offsets, _) = exclusive_scan(&hist, 4096);
        cur = scatter(&cur, &offsets, shift, bits, block_keys);
        shift += 8;
    }
    cur
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn matches_std_stable_sort() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        for &(n, bits, key64) in &[
            (0usize, 32u32, false),
            (1, 32, false),
            (1000, 32, false),
            (5000, 13, false),
            (3000, 45, true),
            (777, 64, true),
        ] {
            let keys: Vec<u32> = (0..n).map(|_| rng.gen()).collect();
            let hi: Vec<u32> = (0..n).map(|_| rng.gen_range(0..64)).collect();
            let p = Pairs {
                keys: keys.clone(),
                keys_hi: key64.then(|| hi.clone()),
                values: (0..n as u32).collect(),
            };
            let got = radix_sort(&p, bits, 256);
            let mask: u64 = if bits == 64 {
                u64::MAX
            } else {
                (1u64 << bits) - 1
            };
            let full =
                |i: usize| (keys[i] as u64 | if key64 { (hi[i] as u64) << 32 } else { 0 }) & mask;
            let mut idx: Vec<usize> = (0..n).collect();
            idx.sort_by_key(|&i| full(i)); // stable
            let want: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
            assert_eq!(got.values, want, "n={n} bits={bits}");
        }
    }

    #[test]
    fn scan_matches_serial() {
        let data: Vec<u32> = (0..10_000u32)
            .map(|i| i.wrapping_mul(2654435761) >> 20)
            .collect();
        let (got, total) = exclusive_scan(&data, 64);
        let mut run = 0u32;
        for (i, &x) in data.iter().enumerate() {
            assert_eq!(got[i], run);
            run = run.wrapping_add(x);
        }
        assert_eq!(total, run);
    }
}
