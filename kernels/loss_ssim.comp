#version 450
// Photometric loss, pass 2: one invocation per (pixel, channel) (256 per workgroup, 2D
// grid) reads the blurred SSIM terms, writes the window's SSIM partials with respect to
// μx, E[x²] and E[xy] as planes [3][3][H][W] (blurred again by the host, then used by
// loss_grad), and the workgroup writes its sums of SSIM and |x − y| to partials[group]
// (subgroupAdd, then one shared slot per subgroup): the host adds them up when it wants
// the loss value, no atomics needed.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
#include "ssim.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint pixels;
} pc;

layout(set = 0, binding = 0) readonly buffer Blurred { float v[]; } blurred; // [3][5][P]
layout(set = 0, binding = 1) writeonly buffer Partials3 { float v[]; } dterms; // [3][3][P]
layout(set = 0, binding = 2) writeonly buffer Sums { vec2 v[]; } sums;         // [groups] (ssim, l1)

shared vec2 s_sg[128];

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    vec2 acc = vec2(0.0);
    if (i < 3u * pc.pixels) {
        uint c = i / pc.pixels, p = i - c * pc.pixels;
        uint b = c * 5u * pc.pixels + p;
        float mx = blurred.v[b], my = blurred.v[b + pc.pixels];
        float exx = blurred.v[b + 2u * pc.pixels], eyy = blurred.v[b + 3u * pc.pixels];
        float exy = blurred.v[b + 4u * pc.pixels];
        float n1 = 2.0 * mx * my + SSIM_C1;
        float n2 = 2.0 * (exy - mx * my) + SSIM_C2;
        float d1 = mx * mx + my * my + SSIM_C1;
        float d2 = (exx - mx * mx) + (eyy - my * my) + SSIM_C2;
        float s = n1 * n2 / (d1 * d2);
        float ds_n1 = n2 / (d1 * d2), ds_n2 = n1 / (d1 * d2), ds_d1 = -s / d1, ds_d2 = -s / d2;
        float a = 2.0 * my * (ds_n1 - ds_n2) + 2.0 * mx * (ds_d1 - ds_d2);
        uint o = c * 3u * pc.pixels + p;
        dterms.v[o] = a;
        dterms.v[o + pc.pixels] = ds_d2;
        dterms.v[o + 2u * pc.pixels] = 2.0 * ds_n2;
        // The raw x and y of this (pixel, channel) are the unblurred terms, not stored here;
        // |x − y| comes from loss_grad. Only SSIM is summed in this pass.
        acc = vec2(s, 0.0);
    }
    vec2 t = subgroupAdd(acc);
    if (subgroupElect()) {
        s_sg[gl_SubgroupID] = t;
    }
    barrier();
    if (gl_LocalInvocationID.x == 0u) {
        vec2 total = vec2(0.0);
        for (uint k = 0u; k < gl_NumSubgroups; k++) {
            total += s_sg[k];
        }
        sums.v[flat_workgroup_id()] = total;
    }
}
