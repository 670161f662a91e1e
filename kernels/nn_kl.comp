#version 450
// KL terms of GOLD's loss and their gradients, one invocation per row (64 per workgroup).
// Mode 0, a diagonal Gaussian posterior against N(0, I): x [rows][2d] holds (μ, log σ²);
// loss = scale · ½ Σ (μ² + σ² − 1 − log σ²), dμ = scale · μ (+ dmu, the gradient reaching
// the mean from elsewhere, when `has_dmu`), d log σ² = scale · ½ (σ² − 1).
// Mode 1, a categorical softmax(x) against Uniform(d): x [rows][d];
// loss = scale · (log d + Σ p log p), dx = scale · p (log p − Σ p log p).
// Per-row values, without the scale, go to `loss` (summed on the host).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint rows;
    uint d;
    uint mode;
    float scale;
    uint has_dmu;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;      // [rows][2d] or [rows][d]
layout(set = 0, binding = 1) readonly buffer Dmu { float v[]; } dmu;  // [rows][d]
layout(set = 0, binding = 2) writeonly buffer Dx { float v[]; } dx;   // like x
layout(set = 0, binding = 3) writeonly buffer Loss { float v[]; } loss; // [rows]

void main() {
    uint row = flat_workgroup_id() * 64u + gl_LocalInvocationID.x;
    if (row >= pc.rows) {
        return;
    }
    float l = 0.0;
    if (pc.mode == 0u) {
        uint base = row * 2u * pc.d;
        for (uint j = 0u; j < pc.d; j++) {
            float mu = x.v[base + j], lv = x.v[base + pc.d + j];
            float var_ = exp(lv);
            l += 0.5 * (mu * mu + var_ - 1.0 - lv);
            float g = pc.scale * mu;
            if (pc.has_dmu != 0u) {
                g += dmu.v[row * pc.d + j];
            }
            dx.v[base + j] = g;
            dx.v[base + pc.d + j] = pc.scale * 0.5 * (var_ - 1.0);
        }
    } else {
        uint base = row * pc.d;
        float mx = -3.402823466e38;
        for (uint j = 0u; j < pc.d; j++) {
            mx = max(mx, x.v[base + j]);
        }
        float z = 0.0;
        for (uint j = 0u; j < pc.d; j++) {
            z += exp(x.v[base + j] - mx);
        }
        float lz = log(z);
        float plogp = 0.0;
        for (uint j = 0u; j < pc.d; j++) {
            float lp = x.v[base + j] - mx - lz;
            plogp += exp(lp) * lp;
        }
        l = log(float(pc.d)) + plogp;
        for (uint j = 0u; j < pc.d; j++) {
            float lp = x.v[base + j] - mx - lz;
            dx.v[base + j] = pc.scale * exp(lp) * (lp - plogp);
        }
    }
    loss.v[row] = l;
}
