#version 450
// Backward of an activation: dx = dy · act'(x) for i < n, x the pre-activation (for ReLU
// the output serves as well, since y > 0 ⇔ x > 0; for ReLU6 too, 0 < y < 6 ⇔ 0 < x < 6); GELU' = Φ(x) + x φ(x) with the same
// A&S erf as the forward. With `accumulate` dx is added to. One invocation per element,
// 256 per workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint n;
    uint act;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;    // [n] pre-activation
layout(set = 0, binding = 1) readonly buffer Dy { float v[]; } dy;  // [n]
layout(set = 0, binding = 2) buffer Dx { float v[]; } dx;           // [n]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.n) {
        return;
    }
    float v = x.v[i];
    float d = 1.0;
    if (pc.act == ACT_RELU) {
        d = v > 0.0 ? 1.0 : 0.0;
    } else if (pc.act == ACT_RELU6) {
        d = v > 0.0 && v < 6.0 ? 1.0 : 0.0;
    } else if (pc.act == ACT_GELU) {
        d = 0.5 * (1.0 + nn_erf(v * 0.7071067811865476))
            + v * 0.3989422804014327 * exp(-0.5 * v * v);
    }
    float g = dy.v[i] * d;
    if (pc.accumulate != 0u) {
        g += dx.v[i];
    }
    dx.v[i] = g;
}
