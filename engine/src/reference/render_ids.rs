//! CPU twin of `render_ids.comp` (f64): nearest codebook row per foreground pixel, the zero
//! feature standing for the background code.

/// Id of background pixels (accumulated opacity below 0.5, or a feature nearer 0 than
/// every codebook row).
pub const BACKGROUND: u32 = u32::MAX;

/// Per pixel: the nearest codebook row, or BACKGROUND where the zero feature is nearer than
/// every row (ties go to the row), with the squared distances to the best and the
/// second-best candidate, the zero feature included (to tell near-ties); BACKGROUND with
/// two zeros where the pixel is transparent.
pub fn render_ids(
    features: &[f32],
    t: &[f32],
    codebook: &[f32],
    channels: usize,
) -> Vec<(u32, f64, f64)> {
    let codes = codebook.len().checked_div(channels).unwrap_or(0);
    t.iter()
        .enumerate()
        .map(|(p, &tp)| {
            if 1.0 - (tp as f64) < 0.5 || codes == 0 {
                return (BACKGROUND, 0.0, 0.0);
            }
            let f = &features[p * channels..(p + 1) * channels];
            let mut best = (0u32, f64::INFINITY, f64::INFINITY);
            for c in 0..codes {
                let e = &codebook[c * channels..(c + 1) * channels];
                let d: f64 = f
                    .iter()
                    .zip(e)
                    .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
                    .sum();
                if d < best.1 {
                    best = (c as u32, d, best.1);
                } else if d < best.2 {
                    best.2 = d;
                }
            }
            let zero: f64 = f.iter().map(|a| (*a as f64).powi(2)).sum();
            if zero < best.1 {
                (BACKGROUND, zero, best.1)
            } else {
                if zero < best.2 {
                    best.2 = zero;
                }
                best
            }
        })
        .collect()
}
