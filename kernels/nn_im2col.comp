#version 450
// im2col for a 2D convolution: from images [batch][C][H][W] to columns
// [batch][C·kh·kw][Ho·Wo] (row index (c·kh + dy)·kw + dx, PyTorch's weight order), zero
// outside the padded image, so that the convolution is the GEMM W[Cout][C·kh·kw] · cols.
// One invocation per column element, 256 per workgroup, 2D grid; batch entries follow
// one another in the flat index. The index is decoded with `div_small`, a float division
// corrected to the exact quotient: CPU devices have no vector integer division and ran the
// seven divisions per element lane by lane.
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

// a / b for b ≥ 1: the float quotient is within a few units of the true one (a few units
// of a's rounding for a ≥ 2^24), and the remainder steps it to the exact value.
uint div_small(uint a, uint b) {
    uint q = uint(float(a) / float(b));
    int r = int(a) - int(q * b);
    while (r < 0) {
        q -= 1u;
        r += int(b);
    }
    while (r >= int(b)) {
        q += 1u;
        r -= int(b);
    }
    return q;
}

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    uint hw = pc.out_h * pc.out_w;
    uint rows = pc.channels * pc.kh * pc.kw;
    if (i >= pc.batch * rows * hw) {
        return;
    }
    uint b = div_small(i, rows * hw);
    uint rest = i - b * rows * hw;
    uint r = div_small(rest, hw), p = rest - r * hw;
    uint c = div_small(r, pc.kh * pc.kw), kk = r - c * pc.kh * pc.kw;
    uint dy = div_small(kk, pc.kw), dx = kk - dy * pc.kw;
    uint oy = div_small(p, pc.out_w), ox = p - oy * pc.out_w;
    int iy = int(oy * pc.stride + dy) - int(pc.pad);
    int ix = int(ox * pc.stride + dx) - int(pc.pad);
    float v = 0.0;
    if (iy >= 0 && ix >= 0 && iy < int(pc.height) && ix < int(pc.width)) {
        v = src.v[((b * pc.channels + c) * pc.height + uint(iy)) * pc.width + uint(ix)];
    }
    cols.v[i] = v;
}
