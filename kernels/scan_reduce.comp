#version 450
// Scan, pass 1: one workgroup sums one block of gl_WorkGroupSize.x * ITEMS elements.
// Invocation t reads elements t, t + WG, t + 2 WG, ... of the block (coalesced), the
// workgroup reduces through subgroupAdd and one shared slot per subgroup, and invocation 0
// writes the block's sum to sums[block_base + block]. Elements past the count read as 0.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "scan.glsl"

layout(set = 0, binding = 1) readonly buffer Src { uint v[]; } src;   // [window] level k
layout(set = 0, binding = 2) writeonly buffer Sums { uint v[]; } sums; // [blocks] level k+1

void main() {
    uint n = window_count();
    uint block = flat_workgroup_id();
    uint wg = gl_WorkGroupSize.x;
    uint start = block * wg * ITEMS;
    if (start >= n) {
        return;
    }
    uint acc = 0u;
    for (uint i = 0u; i < ITEMS; i++) {
        uint idx = start + i * wg + gl_LocalInvocationID.x;
        if (idx < n) {
            acc += src.v[idx];
        }
    }
    uint total = workgroup_sum(acc);
    if (gl_LocalInvocationID.x == 0u) {
        sums.v[pc.block_base + block] = total;
    }
}
