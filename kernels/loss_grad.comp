#version 450
// Photometric loss, pass 3: one invocation per (pixel, channel) (256 per workgroup, 2D
// grid) writes ∂L/∂x = w_l1 · sign(x − y) / M − w_ssim · (Ā + 2x·B̄ + y·C̄) / M, with Ā, B̄, C̄
// the blurred SSIM partials and M = 3 · pixels, into the [P][3] gradient image the raster
// backward reads; its workgroup writes its sum of |x − y| to sums[group].y.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint pixels;
    float w_l1;
    float w_ssim;
} pc;

layout(set = 0, binding = 0) readonly buffer Render { float v[]; } render;     // [P][3]
layout(set = 0, binding = 1) readonly buffer Target { float v[]; } target;     // [P][3]
layout(set = 0, binding = 2) readonly buffer BlurredD { float v[]; } blurred_d; // [3][3][P]
layout(set = 0, binding = 3) writeonly buffer DRgb { float v[]; } d_rgb;       // [P][3]
layout(set = 0, binding = 4) buffer Sums { vec2 v[]; } sums;                   // [groups]

shared float s_sg[128];

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    float l1 = 0.0;
    if (i < 3u * pc.pixels) {
        uint p = i / 3u, c = i - 3u * p;
        float x = render.v[i], y = target.v[i];
        uint o = c * 3u * pc.pixels + p;
        float a = blurred_d.v[o], b = blurred_d.v[o + pc.pixels], cc = blurred_d.v[o + 2u * pc.pixels];
        float m = 3.0 * float(pc.pixels);
        float d = x - y;
        d_rgb.v[i] = pc.w_l1 * sign(d) / m - pc.w_ssim * (a + 2.0 * x * b + y * cc) / m;
        l1 = abs(d);
    }
    float t = subgroupAdd(l1);
    if (subgroupElect()) {
        s_sg[gl_SubgroupID] = t;
    }
    barrier();
    if (gl_LocalInvocationID.x == 0u) {
        float total = 0.0;
        for (uint k = 0u; k < gl_NumSubgroups; k++) {
            total += s_sg[k];
        }
        sums.v[flat_workgroup_id()].y = total;
    }
}
