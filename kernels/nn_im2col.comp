#version 450
// im2col for a 2D convolution: from images [batch][C][H][W] to columns
// [batch][C·kh·kw][Ho·Wo] (row index (c·kh + dy)·kw + dx, PyTorch's weight order), zero
// outside the padded image, so that the convolution is the GEMM W[Cout][C·kh·kw] · cols.
// One invocation per output row segment (b, r, oy): it decodes its indices once and writes
// the Wo columns of that segment, reading the image row iy = oy·stride + dy − pad at
// ox·stride + dx − pad. 256 invocations per workgroup, 2D grid. The decoding uses
// `div_small` (common.glsl); per element it cost more than the copy itself.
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
} pc;

layout(set = 0, binding = 0) readonly buffer Src { float v[]; } src;  // [batch][C][H][W]
layout(set = 0, binding = 1) writeonly buffer Cols { float v[]; } cols; // [batch][C·kh·kw][Ho·Wo]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    uint kk2 = pc.kh * pc.kw;
    uint rows = pc.channels * kk2;
    if (i >= pc.batch * rows * pc.out_h) {
        return;
    }
    // i = (b·rows + r)·Ho + oy
    uint br = div_small(i, pc.out_h), oy = i - br * pc.out_h;
    uint b = div_small(br, rows), r = br - b * rows;
    uint c = div_small(r, kk2), kk = r - c * kk2;
    uint dy = div_small(kk, pc.kw), dx = kk - dy * pc.kw;
    int iy = int(oy * pc.stride + dy) - int(pc.pad);
    bool row_inside = iy >= 0 && iy < int(pc.height);
    uint row = ((b * pc.channels + c) * pc.height + uint(max(iy, 0))) * pc.width;
    uint dst = i * pc.out_w;
    int ix = int(dx) - int(pc.pad);
    for (uint ox = 0u; ox < pc.out_w; ox++) {
        float v = 0.0;
        if (row_inside && ix >= 0 && ix < int(pc.width)) {
            v = src.v[row + uint(ix)];
        }
        cols.v[dst + ox] = v;
        ix += int(pc.stride);
    }
}
