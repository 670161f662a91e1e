#version 450
// LayerNorm over the last axis: y = (x − mean) / sqrt(var + eps) · gamma + beta, with the
// biased variance (PyTorch). One workgroup (64 invocations) per row: each invocation sums a
// strided part of the row, the partial sums meet in shared memory (64 floats), then the
// row is normalised in a second sweep. Mean and 1/σ of every row are also written (for
// the backward pass).
// Variant `sub` (CPU devices): one workgroup is one subgroup (its size a specialization
// constant, full subgroups), whose lanes read consecutive elements of the row and sum by
// subgroupAdd: no shared memory and no barriers, which llvmpipe pays for dearly (the
// 64-invocation form took 1.5 ms for a 256 × 384 LayerNorm).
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
    float eps;
    uint affine;  // 0: gamma = 1, beta = 0
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;         // [rows][n]
layout(set = 0, binding = 1) readonly buffer Gamma { float v[]; } gamma; // [n]
layout(set = 0, binding = 2) readonly buffer Beta { float v[]; } beta;   // [n]
layout(set = 0, binding = 3) writeonly buffer Y { float v[]; } y;        // [rows][n]
layout(set = 0, binding = 4) writeonly buffer Stats { float v[]; } stats; // [rows][2]: mean, 1/σ

#ifndef SUBGROUP_ROW
shared float s_sum[64];
#endif

float row_sum(float part) {
#ifdef SUBGROUP_ROW
    return subgroupAdd(part);
#else
    uint t = gl_LocalInvocationID.x;
    s_sum[t] = part;
    barrier();
    for (uint s = 32u; s > 0u; s >>= 1u) {
        if (t < s) {
            s_sum[t] += s_sum[t + s];
        }
        barrier();
    }
    float total = s_sum[0];
    barrier();
    return total;
#endif
}

void main() {
    uint row = flat_workgroup_id();
    if (row >= pc.rows) {
        return;
    }
    uint t = gl_LocalInvocationID.x;
    uint base = row * pc.n;
    float part = 0.0;
    for (uint i = t; i < pc.n; i += WG) {
        part += x.v[base + i];
    }
    float mean = row_sum(part) / float(pc.n);
    part = 0.0;
    for (uint i = t; i < pc.n; i += WG) {
        float d = x.v[base + i] - mean;
        part += d * d;
    }
    float inv = inversesqrt(row_sum(part) / float(pc.n) + pc.eps);
    for (uint i = t; i < pc.n; i += WG) {
        float v = (x.v[base + i] - mean) * inv;
        if (pc.affine != 0u) {
            v = v * gamma.v[i] + beta.v[i];
        }
        y.v[base + i] = v;
    }
    if (t == 0u) {
        stats.v[2u * row] = mean;
        stats.v[2u * row + 1u] = inv;
    }
}
