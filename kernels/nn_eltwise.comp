#version 450
// Element-wise map with strided gathers: y[iy(i)] = act(sa · a[ia(i)] + sb · b[ib(i)])
// for i < n, where each input's index is (i / div) · stride + (i % mod) · mstride + off and
// the output's (i / y_div) · y_stride + i % y_div + off_y. That one form covers a copy, a
// transpose ([R][C] → [C][R]), adding a bias or a positional embedding broadcast over
// rows, residual sums, picking one channel out of interleaved rows, and writing a block of
// columns of a wider matrix. One invocation per output element, 256 per workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint n;
    uint off_y;
    uint y_div;
    uint y_stride;
    uint a_div;
    uint a_stride;
    uint a_mod;
    uint a_mstride;
    uint a_off;
    uint b_div;
    uint b_stride;
    uint b_mod;
    uint b_mstride;
    uint b_off;
    float sa;
    float sb;
    uint act;
} pc;

layout(set = 0, binding = 0) readonly buffer A { float v[]; } a;
layout(set = 0, binding = 1) readonly buffer B { float v[]; } b;
layout(set = 0, binding = 2) writeonly buffer Y { float v[]; } y;

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.n) {
        return;
    }
    uint ia = (i / pc.a_div) * pc.a_stride + (i % pc.a_mod) * pc.a_mstride + pc.a_off;
    float v = pc.sa * a.v[ia];
    if (pc.sb != 0.0) {
        uint ib = (i / pc.b_div) * pc.b_stride + (i % pc.b_mod) * pc.b_mstride + pc.b_off;
        v += pc.sb * b.v[ib];
    }
    y.v[(i / pc.y_div) * pc.y_stride + i % pc.y_div + pc.off_y] = nn_act(v, pc.act);
}
