#version 450
// Separable Gaussian blur for SSIM: one invocation per output value (256 per workgroup, 2D
// grid) sums the 11 taps of the σ = 1.5 window along x (dir 0) or y (dir 1) of its plane,
// treating samples outside the image as zero. Planes are [planes][H][W].
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "ssim.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint width;
    uint height;
    uint planes;
    uint dir;
} pc;

layout(set = 0, binding = 0) readonly buffer Src { float v[]; } src;  // [planes][H][W]
layout(set = 0, binding = 1) writeonly buffer Dst { float v[]; } dst; // [planes][H][W]

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    uint plane_size = pc.width * pc.height;
    if (i >= pc.planes * plane_size) {
        return;
    }
    uint plane = i / plane_size, r = i - plane * plane_size;
    int y = int(r / pc.width), x = int(r - uint(y) * pc.width);
    float s = 0.0;
    for (int k = -SSIM_RADIUS; k <= SSIM_RADIUS; k++) {
        int xx = pc.dir == 0u ? x + k : x;
        int yy = pc.dir == 0u ? y : y + k;
        if (xx >= 0 && xx < int(pc.width) && yy >= 0 && yy < int(pc.height)) {
            s += ssim_tap(k) * src.v[plane * plane_size + uint(yy) * pc.width + uint(xx)];
        }
    }
    dst.v[i] = s;
}
