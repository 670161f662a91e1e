#version 450
// LayerNorm backward, affine parameters: dgamma[j] = Σ_rows dy · x̂, dbeta[j] = Σ_rows dy,
// x̂ from the saved (mean, 1/σ). Gather form, no atomics: one invocation per column walks
// all rows (64 per workgroup, 2D grid). With `accumulate` both are added to.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint rows;
    uint n;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;          // [rows][n]
layout(set = 0, binding = 1) readonly buffer Stats { float v[]; } stats;  // [rows][2]
layout(set = 0, binding = 2) readonly buffer Dy { float v[]; } dy;        // [rows][n]
layout(set = 0, binding = 3) buffer Dgamma { float v[]; } dgamma;         // [n]
layout(set = 0, binding = 4) buffer Dbeta { float v[]; } dbeta;           // [n]

void main() {
    uint j = flat_workgroup_id() * 64u + gl_LocalInvocationID.x;
    if (j >= pc.n) {
        return;
    }
    float sg = 0.0, sb = 0.0;
    for (uint r = 0u; r < pc.rows; r++) {
        float d = dy.v[r * pc.n + j];
        sg += d * (x.v[r * pc.n + j] - stats.v[2u * r]) * stats.v[2u * r + 1u];
        sb += d;
    }
    if (pc.accumulate != 0u) {
        sg += dgamma.v[j];
        sb += dbeta.v[j];
    }
    dgamma.v[j] = sg;
    dbeta.v[j] = sb;
}
