#version 450
// Separable Gaussian blur for SSIM along x (dir 0) or y (dir 1) of each plane, treating
// samples outside the image as zero. Planes are [planes][H][W]. One invocation computes a
// run of RUN consecutive outputs along the blur direction (256 invocations per workgroup,
// 2D grid): it loads the RUN + 10 samples the run's 11-tap windows cover once into
// registers and forms every output from them, 2.25 loads per output instead of 11. On
// CPU devices each load whose address differs across lanes runs as a loop over the lanes,
// so the loads, not the FMAs, set the blur's time.
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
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

const uint RUN = 8u;
const int SPAN = int(RUN) + 2 * SSIM_RADIUS;

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    bool along_x = pc.dir == 0u;
    // Runs per row (x) and per column (y) of a plane.
    uint runs_x = along_x ? ceil_div(pc.width, RUN) : pc.width;
    uint runs_y = along_x ? pc.height : ceil_div(pc.height, RUN);
    uint per_plane = runs_x * runs_y;
    if (i >= pc.planes * per_plane) {
        return;
    }
    uint plane = div_small(i, per_plane), r = i - plane * per_plane;
    uint ry = div_small(r, runs_x), rx = r - ry * runs_x;
    // The run's first output, its length along the direction and the index step.
    uint x0 = along_x ? rx * RUN : rx, y0 = along_x ? ry : ry * RUN;
    int start = int(along_x ? x0 : y0);
    int len = int(along_x ? pc.width : pc.height);
    uint step = along_x ? 1u : pc.width;
    uint base = plane * pc.width * pc.height + (along_x ? y0 * pc.width : x0);
    float win[SPAN];
    [[unroll]] for (int j = 0; j < SPAN; j++) {
        int p = start + j - SSIM_RADIUS;
        win[j] = p >= 0 && p < len ? src.v[base + uint(p) * step] : 0.0;
    }
    [[unroll]] for (int o = 0; o < int(RUN); o++) {
        if (start + o < len) {
            float s = 0.0;
            [[unroll]] for (int k = -SSIM_RADIUS; k <= SSIM_RADIUS; k++) {
                s += ssim_tap(k) * win[o + k + SSIM_RADIUS];
            }
            dst.v[base + uint(start + o) * step] = s;
        }
    }
}
