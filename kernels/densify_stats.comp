#version 450
// Densification statistics, run after each view's backward: one invocation per Gaussian
// (256 per workgroup, 2D grid). A Gaussian visible in the view (radius > 0) adds the norm of
// its view-space position gradient to grad_sum, one to seen, and keeps its largest screen
// radius. The gradient is taken in NDC units (pixel gradient × half the image size), the
// unit in which the original 3DGS threshold of 2e-4 is stated.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint count;    // Gaussians
    float half_w;  // width / 2
    float half_h;  // height / 2
} pc;

layout(set = 0, binding = 0) readonly buffer Radius { uint v[]; } radius;   // [N] px, 0: culled
layout(set = 0, binding = 1) readonly buffer GradXy { float v[]; } grad_xy; // [N][2] ∂L/∂mean2D (px)
layout(set = 0, binding = 2) buffer GradSum { float v[]; } grad_sum;        // [N]
layout(set = 0, binding = 3) buffer Seen { uint v[]; } seen;                // [N]
layout(set = 0, binding = 4) buffer MaxRadius { uint v[]; } max_radius;     // [N]

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (i >= pc.count) {
        return;
    }
    uint r = radius.v[i];
    if (r == 0u) {
        return;
    }
    vec2 g = vec2(grad_xy.v[2u * i] * pc.half_w, grad_xy.v[2u * i + 1u] * pc.half_h);
    grad_sum.v[i] += length(g);
    seen.v[i] += 1u;
    max_radius.v[i] = max(max_radius.v[i], r);
}
