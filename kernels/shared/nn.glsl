// Helpers shared by the neural-network kernels (nn_*.comp): activations and the counter
// hash behind Gumbel noise. The CPU twins are in engine/src/reference/nn.rs.

const uint ACT_NONE = 0u;
const uint ACT_RELU = 1u;
const uint ACT_GELU = 2u;
// min(max(x, 0), 6): EfficientNet-Lite's activation.
const uint ACT_RELU6 = 3u;

// erf by Abramowitz & Stegun 7.1.26 (|error| ≤ 1.5e-7), enough for f32 GELU.
float nn_erf(float x) {
    float s = sign(x);
    float a = abs(x);
    float t = 1.0 / (1.0 + 0.3275911 * a);
    float y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
                     + 0.254829592) * t * exp(-a * a);
    return s * y;
}

// GELU with the exact erf form, x · Φ(x) (Hugging Face ViT's "gelu").
float nn_act(float x, uint act) {
    if (act == ACT_RELU) {
        return max(x, 0.0);
    }
    if (act == ACT_GELU) {
        return 0.5 * x * (1.0 + nn_erf(x * 0.7071067811865476));
    }
    if (act == ACT_RELU6) {
        return clamp(x, 0.0, 6.0);
    }
    return x;
}

// 32-bit integer hash (PCG output permutation), used as a counter-based generator.
uint nn_hash(uint v) {
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// Uniform in (0, 1) from (seed, index): (j + 0.5) / 2^23 for a 23-bit j, exact in f32,
// never 0 or 1.
float nn_uniform(uint seed, uint index) {
    uint h = nn_hash(index ^ nn_hash(seed));
    return (float(h >> 9u) + 0.5) * (1.0 / 8388608.0);
}

// Standard Gumbel sample −log(−log u). GLSL's log is only accurate to 2^-21 absolute on
// [0.5, 2], far too coarse for −log u with u near 1, so there −log u = 2 atanh(w),
// w = (1 − u)/(1 + u) ≤ 1/3, by its odd series (8 terms: relative error < 1e-8); 1 − u is
// exact for the uniforms above.
float nn_gumbel(uint seed, uint index) {
    float u = nn_uniform(seed, index);
    float e;
    if (u > 0.5) {
        float w = (1.0 - u) / (1.0 + u);
        float w2 = w * w;
        float s = 0.0;
        for (int k = 15; k >= 1; k -= 2) {
            s = s * w2 + 1.0 / float(k);
        }
        e = 2.0 * w * s;
    } else {
        e = -log(u);
    }
    return -log(e);
}

// Standard normal sample from (seed, index) by Box–Muller on the uniforms of indices 2i and
// 2i + 1: √(−2 log u₁) cos(2π u₂), with −log u₁ by the series near u₁ = 1 as in nn_gumbel.
float nn_normal(uint seed, uint index) {
    float u = nn_uniform(seed, 2u * index);
    float e;
    if (u > 0.5) {
        float w = (1.0 - u) / (1.0 + u);
        float w2 = w * w;
        float s = 0.0;
        for (int k = 15; k >= 1; k -= 2) {
            s = s * w2 + 1.0 / float(k);
        }
        e = 2.0 * w * s;
    } else {
        e = -log(u);
    }
    return sqrt(2.0 * e) * cos(6.283185307179586 * nn_uniform(seed, 2u * index + 1u));
}
