#version 450
// y[off_y + i] += alpha · x[off_x + i] for i < n, in place (gradient contributions that
// land on part of an existing gradient). One invocation per element, 256 per
// workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint n;
    uint off_x;
    uint off_y;
    float alpha;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;  // [n]
layout(set = 0, binding = 1) buffer Y { float v[]; } y;           // [n]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.n) {
        return;
    }
    y.v[pc.off_y + i] += pc.alpha * x.v[pc.off_x + i];
}
