#version 450
// Scan, pass 2: one workgroup writes the exclusive prefix sum of one block.
// The block is staged in shared memory with coalesced loads; invocation t then scans its
// ITEMS consecutive elements serially, the per-invocation totals are scanned with
// subgroupExclusiveAdd plus one shared slot per subgroup, and the block's prefix (the
// scanned level-k+1 sum, when SCAN_HAS_PREFIX) is added. src and dst may be the same
// buffer: each workgroup reads its whole block before it writes any of it.
// Shared memory: SCAN_MAX_BLOCK u32 (16 KiB) + 128 subgroup slots.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "scan.glsl"

layout(set = 0, binding = 1) readonly buffer Src { uint v[]; } src;       // [window] level k
layout(set = 0, binding = 2) writeonly buffer Dst { uint v[]; } dst;      // [window] level k, scanned
layout(set = 0, binding = 3) readonly buffer Prefix { uint v[]; } prefix; // [blocks] scanned level k+1
layout(set = 0, binding = 4) writeonly buffer TotalBuf { uint v[]; } total_buf;

shared uint s_data[SCAN_MAX_BLOCK];

void main() {
    uint n = window_count();
    uint block = flat_workgroup_id();
    uint wg = gl_WorkGroupSize.x;
    uint t = gl_LocalInvocationID.x;
    uint start = block * wg * ITEMS;
    if (start >= n && !(start == 0u && (pc.flags & SCAN_WRITE_TOTAL) != 0u)) {
        return;
    }
    for (uint i = 0u; i < ITEMS; i++) {
        uint idx = start + i * wg + t;
        s_data[i * wg + t] = idx < n ? src.v[idx] : 0u;
    }
    barrier();
    uint acc = 0u;
    for (uint i = 0u; i < ITEMS; i++) {
        acc += s_data[t * ITEMS + i];
    }
    // Exclusive scan of the per-invocation sums across the workgroup.
    uint incl = subgroupInclusiveAdd(acc);
    if (gl_SubgroupInvocationID == gl_SubgroupSize - 1u) {
        s_sg[gl_SubgroupID] = incl;
    }
    barrier();
    uint before = 0u;
    uint all = 0u;
    for (uint i = 0u; i < gl_NumSubgroups; i++) {
        uint s = s_sg[i];
        before += i < gl_SubgroupID ? s : 0u;
        all += s;
    }
    uint base = ((pc.flags & SCAN_HAS_PREFIX) != 0u ? prefix.v[pc.block_base + block] : 0u);
    uint run = base + before + incl - acc;
    for (uint i = 0u; i < ITEMS; i++) {
        uint x = s_data[t * ITEMS + i];
        s_data[t * ITEMS + i] = run;
        run += x;
    }
    barrier();
    for (uint i = 0u; i < ITEMS; i++) {
        uint idx = start + i * wg + t;
        if (idx < n) {
            dst.v[idx] = s_data[i * wg + t];
        }
    }
    if ((pc.flags & SCAN_WRITE_TOTAL) != 0u && t == 0u) {
        total_buf.v[pc.total_index] = base + all;
    }
}
