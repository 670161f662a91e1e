#version 450
// Separable Gaussian blur for SSIM along x (dir 0) or y (dir 1) of each plane, treating
// samples outside the image as zero. Planes are [planes][H][W]. One invocation computes a
// run of RUN consecutive outputs along the blur direction (256 invocations per workgroup,
// 2D grid): it loads the RUN + 10 samples the run's 11-tap windows cover once into
// registers and forms every output from them, 2.25 loads per output instead of 11. On
// CPU devices each load whose address differs across lanes runs as a loop over the lanes,
// so the loads, not the FMAs, set the blur's time.
// Variant `pairs` (even widths, shaderInt64): samples move two at a time as one uint64_t,
// which such a device loops over once, like one float. Along x a run's window is widened
// to 20 samples from an even x (10 loads, 4 stores for 8 outputs); along y an invocation
// takes two adjacent columns (18 loads and 8 stores for 16 outputs).
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
#ifdef PAIRS
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#endif
#include "common.glsl"
#include "ssim.glsl"
// @variant pairs: PAIRS=1

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint width;
    uint height;
    uint planes;
    uint dir;
} pc;

#ifdef PAIRS
layout(set = 0, binding = 0) readonly buffer Src { uint64_t v[]; } src;  // [planes][H][W / 2]
layout(set = 0, binding = 1) writeonly buffer Dst { uint64_t v[]; } dst; // [planes][H][W / 2]

vec2 load2(uint j) {
    return uintBitsToFloat(unpack32(src.v[j]));
}
void store2(uint j, vec2 v) {
    dst.v[j] = pack64(floatBitsToUint(v));
}
#else
layout(set = 0, binding = 0) readonly buffer Src { float v[]; } src;  // [planes][H][W]
layout(set = 0, binding = 1) writeonly buffer Dst { float v[]; } dst; // [planes][H][W]
#endif

const uint RUN = 8u;
const int SPAN = int(RUN) + 2 * SSIM_RADIUS;

#ifdef PAIRS
void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    uint half_w = pc.width / 2u; // pairs per row
    if (pc.dir == 0u) {
        uint runs_x = ceil_div(pc.width, RUN);
        uint per_plane = runs_x * pc.height;
        if (i >= pc.planes * per_plane) {
            return;
        }
        uint plane = div_small(i, per_plane), r = i - plane * per_plane;
        uint y = div_small(r, runs_x), rx = r - y * runs_x;
        int x0 = int(rx * RUN);
        uint row = (plane * pc.height + y) * half_w; // the row's first pair
        // Samples x0 − 6 ... x0 + 13: pair j holds x0 − 6 + 2j and the next.
        const int NP = (int(RUN) + 2 * SSIM_RADIUS + 2) / 2;
        float win[2 * NP];
        [[unroll]] for (int j = 0; j < NP; j++) {
            int x = x0 - 6 + 2 * j;
            vec2 v = x >= 0 && x < int(pc.width) ? load2(row + uint(x) / 2u) : vec2(0.0);
            win[2 * j] = v.x;
            win[2 * j + 1] = v.y;
        }
        [[unroll]] for (int m = 0; m < int(RUN) / 2; m++) {
            if (x0 + 2 * m < int(pc.width)) {
                vec2 o = vec2(0.0);
                [[unroll]] for (int k = -SSIM_RADIUS; k <= SSIM_RADIUS; k++) {
                    o.x += ssim_tap(k) * win[2 * m + k + 6];
                    o.y += ssim_tap(k) * win[2 * m + 1 + k + 6];
                }
                store2(row + uint(x0) / 2u + uint(m), o);
            }
        }
    } else {
        uint runs_y = ceil_div(pc.height, RUN);
        uint per_plane = half_w * runs_y;
        if (i >= pc.planes * per_plane) {
            return;
        }
        uint plane = div_small(i, per_plane), r = i - plane * per_plane;
        uint ry = div_small(r, half_w), px = r - ry * half_w; // column pair px
        int y0 = int(ry * RUN);
        uint col = plane * pc.height * half_w + px;
        vec2 win[SPAN];
        [[unroll]] for (int j = 0; j < SPAN; j++) {
            int y = y0 + j - SSIM_RADIUS;
            win[j] = y >= 0 && y < int(pc.height) ? load2(col + uint(y) * half_w) : vec2(0.0);
        }
        [[unroll]] for (int o = 0; o < int(RUN); o++) {
            if (y0 + o < int(pc.height)) {
                vec2 s = vec2(0.0);
                [[unroll]] for (int k = -SSIM_RADIUS; k <= SSIM_RADIUS; k++) {
                    s += ssim_tap(k) * win[o + k + SSIM_RADIUS];
                }
                store2(col + uint(y0 + o) * half_w, s);
            }
        }
    }
}
#else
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
#endif
