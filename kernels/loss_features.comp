#version 450
// Identity feature loss: one invocation per (pixel, channel) (256 per workgroup, 2D grid).
// Builds the target F*_u,c = Σ_k M_k(u) · e[code_k][c] from K supervision masks and the
// codebook (GOLD: code_k = argmax γ_k; oracle: one-hot GT instance masks and class ids),
// and writes ∂L/∂F = 2 λ (F − F*) / P for L = λ · (1/P) Σ_u ||F_u − F*_u||², with P pixels,
// as rows of D + (D mod 2) floats (the last one 0 for odd D).
// Each workgroup writes its sum of squared differences to sums[group].
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
#include "features.glsl"
// @variant f16: FEAT_F16=1

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint pixels;
    uint channels;  // D
    uint masks;     // K
    float weight;   // λ
} pc;

layout(set = 0, binding = 0) readonly buffer Rendered { FEAT_T v[]; } rendered; // [P][D]
layout(set = 0, binding = 1) readonly buffer Masks { float v[]; } masks;         // [K][P]
layout(set = 0, binding = 2) readonly buffer Codes { uint v[]; } codes;          // [K]
layout(set = 0, binding = 3) readonly buffer Codebook { float v[]; } codebook;   // [C][D]
layout(set = 0, binding = 4) writeonly buffer DFeatures { float v[]; } d_features; // [P][DS]
layout(set = 0, binding = 5) writeonly buffer Sums { float v[]; } sums;          // [groups]

shared float s_sg[128];

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    uint D = pc.channels;
    float sq = 0.0;
    if (i < pc.pixels * D) {
        uint p = i / D, c = i - p * D;
        float target = 0.0;
        for (uint k = 0u; k < pc.masks; k++) {
            float m = masks.v[k * pc.pixels + p];
            if (m != 0.0) {
                target += m * codebook.v[codes.v[k] * D + c];
            }
        }
        float diff = float(rendered.v[i]) - target;
        // Rows of ∂L/∂F are padded to an even stride (raster_bwd reads channel pairs).
        uint ds = feature_grad_stride(D);
        d_features.v[p * ds + c] = 2.0 * pc.weight * diff / float(pc.pixels);
        if (c + 1u == D && ds > D) {
            d_features.v[p * ds + D] = 0.0;
        }
        sq = diff * diff;
    }
    float t = subgroupAdd(sq);
    if (subgroupElect()) {
        s_sg[gl_SubgroupID] = t;
    }
    barrier();
    if (gl_LocalInvocationID.x == 0u) {
        float total = 0.0;
        for (uint k = 0u; k < gl_NumSubgroups; k++) {
            total += s_sg[k];
        }
        sums.v[flat_workgroup_id()] = total;
    }
}
