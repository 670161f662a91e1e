#version 450
// Opacity reset (SPEC §4): one invocation per Gaussian (256 per workgroup, 2D grid).
// σ(o) ← min(σ(o), max_opacity), done on the logit, and the opacity group's Adam moments
// start afresh, as the original 3DGS replaces the tensor in its optimiser.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint count;
    float max_logit;  // logit(max_opacity)
} pc;

layout(set = 0, binding = 0) buffer Opacity { float v[]; } opacity;  // [N] logits
layout(set = 0, binding = 1) writeonly buffer Moment1 { float v[]; } m1;  // [N]
layout(set = 0, binding = 2) writeonly buffer Moment2 { float v[]; } m2;  // [N]

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (i >= pc.count) {
        return;
    }
    opacity.v[i] = min(opacity.v[i], pc.max_logit);
    m1.v[i] = 0.0;
    m2.v[i] = 0.0;
}
