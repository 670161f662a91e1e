#version 450
// Photometric loss, pass 1: one invocation per (pixel, channel) (256 per workgroup, 2D
// grid) writes the five SSIM terms x, y, x², y², xy of the rendered image x and the target
// y as planes [3 channels][5][H][W], ready for the separable blur.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint pixels;
} pc;

layout(set = 0, binding = 0) readonly buffer Render { float v[]; } render;  // [P][3]
layout(set = 0, binding = 1) readonly buffer Target { float v[]; } target;  // [P][3]
layout(set = 0, binding = 2) writeonly buffer Terms { float v[]; } terms;   // [3][5][P]

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (i >= 3u * pc.pixels) {
        return;
    }
    uint p = i / 3u, c = i - 3u * p;
    float x = render.v[i], y = target.v[i];
    uint base = c * 5u * pc.pixels + p;
    terms.v[base] = x;
    terms.v[base + pc.pixels] = y;
    terms.v[base + 2u * pc.pixels] = x * x;
    terms.v[base + 3u * pc.pixels] = y * y;
    terms.v[base + 4u * pc.pixels] = x * y;
}
