#version 450
// Fused Adam for one parameter group: one invocation per scalar parameter (256 per
// workgroup, 2D grid). m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², p ← p − lr · m̂ / (√v̂ + ε)
// with bias-corrected m̂ = m / (1 − β₁ᵗ), v̂ = v / (1 − β₂ᵗ). The values that change every
// iteration (lr, 1 − β₁ᵗ, 1 − β₂ᵗ) are read from `hyper` at 3 · hyper_index, a host-visible
// buffer the host rewrites before each submission, so the recorded program is reused. Selective mode skips parameters of Gaussians that were not visible in
// this view (radius 0), leaving their moments untouched. A parameter that becomes NaN or
// infinite is not written; it sets bit 0 of flags[pc.flag_index] so the host can stop the
// fit naming the group. Variant `f16`: also writes an f16 copy (features rendered in f16).
// `split` gives two learning rates within one interleaved group (SH: DC and the rest).
// With max_norm > 0 the gradient is first scaled by min(1, max_norm / (‖g‖∞ + 1e-6)), the
// ∞-norm of the whole model read from clip_norm[0] (float bits, merged by nn_clip): the
// clipping rule of PyTorch's clip_grad_norm_, applied here so it costs no pass of its own.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
// @variant f16: OUT_F16=1
#ifdef OUT_F16
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#endif

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    float beta1;
    float beta2;
    float eps;
    uint hyper_index;  // this group's (lr, 1 − β₁ᵗ, 1 − β₂ᵗ) in hyper
    uint count;        // scalars in the group
    uint stride;       // scalars per Gaussian (for selective mode)
    uint selective;    // 1: skip Gaussians with radius 0
    uint flag_index;
    uint split;        // scalars i with i % stride ≥ split use the next hyper entry
    float max_norm;    // > 0: clip by the ∞-norm in clip_norm (0: no clipping)
} pc;

layout(set = 0, binding = 0) buffer Params { float v[]; } params;       // [count]
layout(set = 0, binding = 1) readonly buffer Grads { float v[]; } grads; // [count]
layout(set = 0, binding = 2) buffer Moment1 { float v[]; } m1;          // [count]
layout(set = 0, binding = 3) buffer Moment2 { float v[]; } m2;          // [count]
layout(set = 0, binding = 4) readonly buffer Radius { uint v[]; } radius; // [count / stride]
layout(set = 0, binding = 5) buffer Flags { uint v[]; } flags;          // [flag_index + 1]
layout(set = 0, binding = 7) readonly buffer Hyper { float v[]; } hyper; // [groups][3]
layout(set = 0, binding = 8) readonly buffer ClipNorm { uint v[]; } clip_norm; // [1]: float bits
#ifdef OUT_F16
layout(set = 0, binding = 6) writeonly buffer ParamsF16 { float16_t v[]; } params_f16; // [count]
#endif

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (i >= pc.count) {
        return;
    }
    if (pc.selective != 0u && radius.v[i / pc.stride] == 0u) {
        return;
    }
    uint h = pc.hyper_index + ((i % pc.stride) >= pc.split ? 1u : 0u);
    float lr = hyper.v[3u * h];
    float bias1 = hyper.v[3u * h + 1u];
    float bias2 = hyper.v[3u * h + 2u];
    float g = grads.v[i];
    if (pc.max_norm > 0.0) {
        float coef = pc.max_norm / (uintBitsToFloat(clip_norm.v[0]) + 1e-6);
        if (coef < 1.0) {
            g *= coef;
        }
    }
    float m = pc.beta1 * m1.v[i] + (1.0 - pc.beta1) * g;
    float v = pc.beta2 * m2.v[i] + (1.0 - pc.beta2) * g * g;
    float p = params.v[i] - lr * (m / bias1) / (sqrt(v / bias2) + pc.eps);
    if (isnan(p) || isinf(p) || isnan(m) || isinf(v)) {
        atomicOr(flags.v[pc.flag_index], 1u);
        return;
    }
    m1.v[i] = m;
    m2.v[i] = v;
    params.v[i] = p;
#ifdef OUT_F16
    params_f16.v[i] = float16_t(p);
#endif
}
