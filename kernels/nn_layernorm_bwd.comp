#version 450
// LayerNorm backward, input gradient, from the forward's saved per-row (mean, 1/σ):
// x̂ = (x − mean)/σ, g = dy · gamma (dy without affine), dx = (g − mean(g) − x̂ · mean(g x̂))/σ.
// One workgroup (64 invocations) per row: two strided partial sums meet in shared memory
// (64 floats), then the row is written. With `accumulate` dx is added to.
// Variant `sub` (CPU devices): one workgroup is one subgroup whose lanes read consecutive
// elements and sum by subgroupAdd, without shared memory or barriers (nn_layernorm.comp).
// @variant sub: SUBGROUP_ROW=1
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"

#ifdef SUBGROUP_ROW
layout(local_size_x_id = 0) in;
#else
layout(local_size_x = 64) in;
#endif
const uint WG = gl_WorkGroupSize.x;

layout(push_constant) uniform Push {
    uint rows;
    uint n;
    uint affine;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;          // [rows][n]
layout(set = 0, binding = 1) readonly buffer Stats { float v[]; } stats;  // [rows][2]
layout(set = 0, binding = 2) readonly buffer Gamma { float v[]; } gamma;  // [n]
layout(set = 0, binding = 3) readonly buffer Dy { float v[]; } dy;        // [rows][n]
layout(set = 0, binding = 4) buffer Dx { float v[]; } dx;                 // [rows][n]

#ifndef SUBGROUP_ROW
shared float s_a[64];
shared float s_b[64];
#endif

void main() {
    uint row = flat_workgroup_id();
    if (row >= pc.rows) {
        return;
    }
    uint t = gl_LocalInvocationID.x;
    uint base = row * pc.n;
    float mean = stats.v[2u * row], inv = stats.v[2u * row + 1u];
    float pa = 0.0, pb = 0.0;
    for (uint i = t; i < pc.n; i += WG) {
        float g = dy.v[base + i] * (pc.affine != 0u ? gamma.v[i] : 1.0);
        pa += g;
        pb += g * (x.v[base + i] - mean) * inv;
    }
#ifdef SUBGROUP_ROW
    float mg = subgroupAdd(pa) / float(pc.n), mgx = subgroupAdd(pb) / float(pc.n);
#else
    s_a[t] = pa;
    s_b[t] = pb;
    barrier();
    for (uint s = 32u; s > 0u; s >>= 1u) {
        if (t < s) {
            s_a[t] += s_a[t + s];
            s_b[t] += s_b[t + s];
        }
        barrier();
    }
    float mg = s_a[0] / float(pc.n), mgx = s_b[0] / float(pc.n);
#endif
    for (uint i = t; i < pc.n; i += WG) {
        float g = dy.v[base + i] * (pc.affine != 0u ? gamma.v[i] : 1.0);
        float xh = (x.v[base + i] - mean) * inv;
        float v = (g - mg - xh * mgx) * inv;
        if (pc.accumulate != 0u) {
            v += dx.v[base + i];
        }
        dx.v[base + i] = v;
    }
}
