#version 450
// Indirect-dispatch arguments from a count that lives on the device.
// One invocation handles one entry of `entries`: it reads n = min(count_buf[count_index],
// capacity), divides it `repeats` times by `divisor` (rounding up), subtracts `base`,
// clamps to [0, max_groups], and writes that many workgroups as a 2D grid (x ≤ 32768) to
// args[entry]; when out_index != 0xffffffff it also writes groups * mul to
// counts_out[out_index] (the element count of a dependent pass, e.g. a histogram scan).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

struct Entry {
    uint count_index;
    uint capacity;
    uint divisor;
    uint repeats;
    uint base;
    uint max_groups;
    uint out_index;
    uint mul;
};

layout(push_constant) uniform Push {
    uint num_entries;
} pc;

layout(set = 0, binding = 0) readonly buffer CountBuf { uint v[]; } count_buf;
layout(set = 0, binding = 1) readonly buffer Entries { Entry e[]; } entries;  // [num_entries]
layout(set = 0, binding = 2) writeonly buffer Args { uint v[]; } args;        // [num_entries][3]
layout(set = 0, binding = 3) writeonly buffer CountsOut { uint v[]; } counts_out;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= pc.num_entries) {
        return;
    }
    Entry e = entries.e[i];
    uint n = min(count_buf.v[e.count_index], e.capacity);
    uint g = level_count(n, e.repeats, e.divisor);
    g = g > e.base ? min(g - e.base, e.max_groups) : 0u;
    uint x = min(g, 32768u);
    uint y = x == 0u ? 1u : ceil_div(g, x);
    args.v[3u * i + 0u] = x;
    args.v[3u * i + 1u] = y;
    args.v[3u * i + 2u] = 1u;
    if (e.out_index != 0xffffffffu) {
        counts_out.v[e.out_index] = g * e.mul;
    }
}
