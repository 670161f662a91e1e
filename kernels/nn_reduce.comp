#version 450
// Reduction along one axis of a tensor viewed as [outer][axis][inner] (inner contiguous):
// one invocation per line (64 per workgroup) walks the axis. Ops: 0 sum, 1 mean, 2 max,
// 3 argmax (first index of the largest value, written as an exact float; axis ≤ 2^24).
// Output [outer][inner].
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint outer;
    uint axis;
    uint inner;
    uint op;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;   // [outer][axis][inner]
layout(set = 0, binding = 1) writeonly buffer Y { float v[]; } y;  // [outer][inner]

void main() {
    uint line = flat_workgroup_id() * 64u + gl_LocalInvocationID.x;
    if (line >= pc.outer * pc.inner) {
        return;
    }
    uint o = line / pc.inner, in_ = line - o * pc.inner;
    uint base = o * pc.axis * pc.inner + in_;
    float acc = pc.op >= 2u ? -3.402823466e38 : 0.0;
    uint arg = 0u;
    for (uint a = 0u; a < pc.axis; a++) {
        float v = x.v[base + a * pc.inner];
        if (pc.op >= 2u) {
            if (v > acc || a == 0u) {
                acc = v;
                arg = a;
            }
        } else {
            acc += v;
        }
    }
    if (pc.op == 1u) {
        acc /= float(max(pc.axis, 1u));
    }
    y.v[line] = pc.op == 3u ? float(arg) : acc;
}
