#version 450
// col2im, the backward of nn_im2col: the gradient of images [batch][C][H][W] from the
// gradient of columns [batch][C·kh·kw][Ho·Wo]. Gather form, no atomics: one invocation per
// image element sums the column entries that read it. It loops over the output positions
// whose window covers it, oy ∈ [⌈(iy + pad − kh + 1)/stride⌉, ⌊(iy + pad)/stride⌋] within
// [0, Ho) with dy = iy + pad − oy·stride (the same along x), so the loop body needs no
// division: CPU devices run integer division lane by lane. With `accumulate` dst is added
// to. 256 invocations per workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint batch;
    uint channels;
    uint height;
    uint width;
    uint kh;
    uint kw;
    uint stride;
    uint pad;
    uint out_h;
    uint out_w;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) readonly buffer Cols { float v[]; } cols; // [batch][C·kh·kw][Ho·Wo]
layout(set = 0, binding = 1) buffer Dst { float v[]; } dst;            // [batch][C][H][W]

// The output positions o ∈ [lo, hi) whose window of `k` taps at `stride` covers input
// position t = i + pad.
uvec2 covering(uint t, uint k, uint out_n) {
    uint lo = t + 1u > k ? div_small(t + 1u - k + pc.stride - 1u, pc.stride) : 0u;
    uint hi = min(div_small(t, pc.stride) + 1u, out_n);
    return uvec2(lo, max(lo, hi));
}

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    uint plane = pc.height * pc.width;
    if (i >= pc.batch * pc.channels * plane) {
        return;
    }
    uint bc = div_small(i, plane), rest = i - bc * plane;
    uint b = div_small(bc, pc.channels), c = bc - b * pc.channels;
    uint iy = div_small(rest, pc.width), ix = rest - iy * pc.width;
    uint hw = pc.out_h * pc.out_w;
    uint rows = pc.channels * pc.kh * pc.kw;
    uint ty = iy + pc.pad, tx = ix + pc.pad;
    uvec2 ry = covering(ty, pc.kh, pc.out_h);
    uvec2 rx = covering(tx, pc.kw, pc.out_w);
    uint base = (b * rows + c * pc.kh * pc.kw) * hw;
    float acc = 0.0;
    for (uint oy = ry.x; oy < ry.y; oy++) {
        uint dy = ty - oy * pc.stride;
        uint rowy = base + dy * pc.kw * hw + oy * pc.out_w;
        for (uint ox = rx.x; ox < rx.y; ox++) {
            uint dx = tx - ox * pc.stride;
            acc += cols.v[rowy + dx * hw + ox];
        }
    }
    if (pc.accumulate != 0u) {
        acc += dst.v[i];
    }
    dst.v[i] = acc;
}
