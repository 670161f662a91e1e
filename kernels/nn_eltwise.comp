#version 450
// Element-wise map with strided gathers: y[iy(i)] = act(sa · a[ia(i)] + sb · b[ib(i)])
// for i < n, where each input's index is (i / div) · stride + (i % mod) · mstride + off and
// the output's (i / y_div) · y_stride + i % y_div + off_y. That one form covers a copy, a
// transpose ([R][C] → [C][R]), adding a bias or a positional embedding broadcast over
// rows, residual sums, picking one channel out of interleaved rows, and writing a block of
// columns of a wider matrix. One invocation per output element, 256 per workgroup, 2D grid.
// The index maps divide by multiplying (nn_div): with integer divides the kernel ran at
// under 0.1 G elements/s on lavapipe.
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
    uint y_div_m;
    uint a_div_m;
    uint a_mod_m;
    uint b_div_m;
    uint b_mod_m;
    uint shifts;
} pc;

// i / d by the host's multiplier m and shift (nn::fast_div): no integer divide, which a
// CPU device runs lane by lane. `slot` picks the shift out of pc.shifts.
uint nn_div(uint i, uint m, uint slot) {
    uint s = (pc.shifts >> (5u * slot)) & 31u;
    if (m == 0u) {
        return i >> s;
    }
    uint hi;
    uint lo;
    umulExtended(i, m, hi, lo);
    return hi >> s;
}

layout(set = 0, binding = 0) readonly buffer A { float v[]; } a;
layout(set = 0, binding = 1) readonly buffer B { float v[]; } b;
layout(set = 0, binding = 2) writeonly buffer Y { float v[]; } y;

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.n) {
        return;
    }
    uint a_rem = i - nn_div(i, pc.a_mod_m, 2u) * pc.a_mod;
    uint ia = nn_div(i, pc.a_div_m, 1u) * pc.a_stride + a_rem * pc.a_mstride + pc.a_off;
    float v = pc.sa * a.v[ia];
    if (pc.sb != 0.0) {
        uint b_rem = i - nn_div(i, pc.b_mod_m, 4u) * pc.b_mod;
        uint ib = nn_div(i, pc.b_div_m, 3u) * pc.b_stride + b_rem * pc.b_mstride + pc.b_off;
        v += pc.sb * b.v[ib];
    }
    uint yq = nn_div(i, pc.y_div_m, 0u);
    y.v[yq * pc.y_stride + (i - yq * pc.y_div) + pc.off_y] = nn_act(v, pc.act);
}
