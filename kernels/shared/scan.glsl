// Bindings and block reduction shared by the scan kernels.
//
// A scan block is gl_WorkGroupSize.x * ITEMS consecutive u32 (both specialization
// constants, chosen per device; at most SCAN_MAX_BLOCK). Level 0 is
// the user's array; level k+1 holds one sum per block of level k. The element count of
// level 0 is read from `count_buf.v[pc.count_index]` (clamped to pc.capacity), so the same
// kernels serve a host-known count and a count produced on the device.
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require

layout(local_size_x_id = 0) in;
layout(constant_id = 1) const uint ITEMS = 16u;
const uint SCAN_MAX_BLOCK = 4096u;

layout(push_constant) uniform Push {
    uint count_index; // index of the level-0 count in count_buf
    uint capacity;    // level-0 count is clamped to this
    uint level;       // which level this dispatch scans
    uint elem_base;   // first element of this level bound at offset 0 (window base)
    uint block_base;  // global block index of this dispatch's workgroup 0
    uint flags;       // SCAN_HAS_PREFIX | SCAN_WRITE_TOTAL
    uint total_index; // where the grand total goes in total_buf
} pc;

const uint SCAN_HAS_PREFIX = 1u;
const uint SCAN_WRITE_TOTAL = 2u;

layout(set = 0, binding = 0) readonly buffer CountBuf { uint v[]; } count_buf;

shared uint s_sg[128];

// Number of elements of this dispatch's level, relative to the bound window.
uint window_count() {
    uint n = min(count_buf.v[pc.count_index], pc.capacity);
    n = level_count(n, pc.level, gl_WorkGroupSize.x * ITEMS);
    return n > pc.elem_base ? n - pc.elem_base : 0u;
}

// Sum of `x` over the workgroup, valid in every invocation. Contains barriers.
uint workgroup_sum(uint x) {
    uint s = subgroupAdd(x);
    if (subgroupElect()) {
        s_sg[gl_SubgroupID] = s;
    }
    barrier();
    uint total = 0u;
    for (uint i = 0u; i < gl_NumSubgroups; i++) {
        total += s_sg[i];
    }
    barrier();
    return total;
}
