//! CPU twin of `adam.comp` (f64 arithmetic on f32 storage, as the kernel's f32 steps).

/// One Adam step in place; `visible` (per scalar) skips invisible entries when given.
/// Returns whether any update was non-finite (and skipped).
#[allow(clippy::too_many_arguments)]
pub fn adam_step(
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    lr: f64,
    t: u32,
    (beta1, beta2, eps): (f64, f64, f64),
    visible: Option<&dyn Fn(usize) -> bool>,
) -> bool {
    let b1 = 1.0 - beta1.powi(t as i32);
    let b2 = 1.0 - beta2.powi(t as i32);
    let mut bad = false;
    for i in 0..params.len() {
        if visible.is_some_and(|f| !f(i)) {
            continue;
        }
        let g = grads[i] as f64;
        let mi = beta1 * m[i] as f64 + (1.0 - beta1) * g;
        let vi = beta2 * v[i] as f64 + (1.0 - beta2) * g * g;
        let p = params[i] as f64 - lr * (mi / b1) / ((vi / b2).sqrt() + eps);
        if !p.is_finite() || !mi.is_finite() || !vi.is_finite() {
            bad = true;
            continue;
        }
        m[i] = mi as f32;
        v[i] = vi as f32;
        params[i] = p as f32;
    }
    bad
}
