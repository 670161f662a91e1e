//! The kernels' counter-based random stream on the host (kernels/shared/nn.glsl): seeds of
//! the device's samples, weight initialisation, and the trainer's draws all come from it,
//! so one (seed, index) names the same number on either side.

/// The kernels' counter hash.
pub fn hash(v: u32) -> u32 {
    let state = v.wrapping_mul(747796405).wrapping_add(2891336453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277803737);
    (word >> 22) ^ word
}

/// Uniform in (0, 1) from (seed, index), as `nn_uniform`.
pub fn uniform(seed: u32, index: u32) -> f64 {
    let h = hash(index ^ hash(seed));
    ((h >> 9) as f64 + 0.5) / 8388608.0
}

/// Gumbel(0, 1) from (seed, index), as the π softmax's noise.
pub fn gumbel(seed: u32, index: u32) -> f64 {
    -(-uniform(seed, index).ln()).ln()
}

/// Standard normal from (seed, index), as `nn_normal` (Box–Muller on uniforms 2i, 2i + 1).
pub fn normal(seed: u32, index: u32) -> f64 {
    let u1 = uniform(seed, 2 * index);
    let u2 = uniform(seed, 2 * index + 1);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
