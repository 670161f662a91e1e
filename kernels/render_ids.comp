#version 450
// Identity maps: one invocation per pixel (64 per workgroup). A pixel whose accumulated
// opacity 1 − T is below 0.5 is background (0xffffffff); otherwise its id is the codebook
// row nearest to its rendered feature, argmin_c ||F_u − e_c||² (ties: the lower c), unless
// the zero feature is nearer still: the identity loss's target where no mask lies is 0, so
// 0 is the background's code (ties go to the codebook row). The codebook is read from
// global memory (C × D floats, shared by every pixel, cache-resident).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "features.glsl"
// @variant f16: FEAT_F16=1

layout(local_size_x = 64) in;

const uint BACKGROUND = 0xffffffffu;

layout(push_constant) uniform Push {
    uint num_pixels;
    uint channels;   // D
    uint codes;      // C
} pc;

layout(set = 0, binding = 0) readonly buffer Features { FEAT_T v[]; } features; // [P][D]
layout(set = 0, binding = 1) readonly buffer OutT { float v[]; } out_t;         // [P]
layout(set = 0, binding = 2) readonly buffer Codebook { float v[]; } codebook;  // [C][D]
layout(set = 0, binding = 3) writeonly buffer Ids { uint v[]; } ids;            // [P]

void main() {
    uint p = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (p >= pc.num_pixels) {
        return;
    }
    if (1.0 - out_t.v[p] < 0.5 || pc.codes == 0u) {
        ids.v[p] = BACKGROUND;
        return;
    }
    uint D = pc.channels;
    float zero_d = 0.0;
    for (uint k = 0u; k < D; k++) {
        float f = float(features.v[p * D + k]);
        zero_d += f * f;
    }
    uint best = 0u;
    float best_d = 1.0 / 0.0;
    for (uint c = 0u; c < pc.codes; c++) {
        float dist = 0.0;
        for (uint k = 0u; k < D; k++) {
            float e = float(features.v[p * D + k]) - codebook.v[c * D + k];
            dist += e * e;
        }
        if (dist < best_d) {
            best_d = dist;
            best = c;
        }
    }
    ids.v[p] = zero_d < best_d ? BACKGROUND : best;
}
