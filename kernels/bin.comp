#version 450
// Tile binning: one invocation per Gaussian (64 per workgroup). A visible Gaussian writes one
// intersection per tile of its rectangle, row-major, at offsets[i] + k (the exclusive scan
// of the tile counts): key = (tile id : high word, depth float bits : low word; depths are
// positive, so the bits sort like the floats), value = Gaussian index. Intersections at or
// past the capacity are not written; they set bit 0 of flags.v[overflow_index] so the host
// can grow the buffers and redo the frame.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint num_gaussians;
    uint tiles_x;
    uint capacity;    // intersections the key/value buffers hold
    uint overflow_index;
} pc;

layout(set = 0, binding = 0) readonly buffer TileRect { uvec4 v[]; } tile_rect;   // [N]
layout(set = 0, binding = 1) readonly buffer TileCount { uint v[]; } tile_count;  // [N]
layout(set = 0, binding = 2) readonly buffer Offsets { uint v[]; } offsets;       // [N] scanned counts
layout(set = 0, binding = 3) readonly buffer Depth { float v[]; } depth;          // [N]
layout(set = 0, binding = 4) writeonly buffer KeysLo { uint v[]; } keys_lo;       // [capacity]
layout(set = 0, binding = 5) writeonly buffer KeysHi { uint v[]; } keys_hi;       // [capacity]
layout(set = 0, binding = 6) writeonly buffer Values { uint v[]; } values;        // [capacity]
layout(set = 0, binding = 7) buffer Flags { uint v[]; } flags;                    // [overflow_index + 1]

void main() {
    uint i = gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    if (i >= pc.num_gaussians) {
        return;
    }
    uint count = tile_count.v[i];
    if (count == 0u) {
        return;
    }
    uint base = offsets.v[i];
    if (base + count > pc.capacity || base + count < base) {
        atomicOr(flags.v[pc.overflow_index], 1u);
    }
    uvec4 r = tile_rect.v[i];
    uint dbits = floatBitsToUint(depth.v[i]);
    uint k = base;
    for (uint y = r.y; y < r.w; y++) {
        for (uint x = r.x; x < r.z; x++) {
            if (k < pc.capacity) {
                keys_lo.v[k] = dbits;
                keys_hi.v[k] = y * pc.tiles_x + x;
                values.v[k] = i;
            }
            k++;
        }
    }
}
