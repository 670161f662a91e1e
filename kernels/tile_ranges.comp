#version 450
// Tile ranges: one invocation per sorted intersection (64 per workgroup). Where the tile id
// changes between neighbours, the intersection starts (or ends) its tile's list:
// ranges[tile] = (first, one past last). Tiles without intersections keep the (0, 0) the
// host fills in beforehand. The count is the binned total, clamped to the capacity.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint capacity;
    uint count_index;
} pc;

layout(set = 0, binding = 0) readonly buffer CountBuf { uint v[]; } count_buf;
layout(set = 0, binding = 1) readonly buffer KeysHi { uint v[]; } keys_hi;   // [n] sorted tile ids
layout(set = 0, binding = 2) writeonly buffer Ranges { uvec2 v[]; } ranges;  // [tiles]

void main() {
    uint n = min(count_buf.v[pc.count_index], pc.capacity);
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (i >= n) {
        return;
    }
    uint tile = keys_hi.v[i];
    if (i == 0u || keys_hi.v[i - 1u] != tile) {
        ranges.v[tile].x = i;
    }
    if (i + 1u == n || keys_hi.v[i + 1u] != tile) {
        ranges.v[tile].y = i + 1u;
    }
}
