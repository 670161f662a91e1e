//! CPU twin of `scan_reduce` + `scan_downsweep`: block sums, recursive scan of the sums,
//! then per-block exclusive scans offset by the block's prefix.

/// Exclusive prefix sum with wrapping u32 arithmetic (as on the device); returns the total.
pub fn exclusive_scan(data: &[u32], block: usize) -> (Vec<u32>, u32) {
    let block = block.max(1);
    if data.len() <= block {
        let mut out = Vec::with_capacity(data.len());
        let mut run = 0u32;
        for &x in data {
            out.push(run);
            run = run.wrapping_add(x);
        }
        return (out, run);
    }
    // scan_reduce
    let sums: Vec<u32> = data
        .chunks(block)
        .map(|c| c.iter().fold(0u32, |a, &x| a.wrapping_add(x)))
        .collect();
    let (prefix, total) = exclusive_scan(&sums, block);
    // scan_downsweep
    let mut out = Vec::with_capacity(data.len());
    for (c, p) in data.chunks(block).zip(prefix) {
        let mut run = p;
        for &x in c {
            out.push(run);
            run = run.wrapping_add(x);
        }
    }
    (out, total)
}
