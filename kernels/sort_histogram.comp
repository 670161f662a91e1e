#version 450
// Radix sort, pass 1 of each digit: one workgroup counts the 8-bit digits of one block of
// pc.block_keys keys. The workgroup walks its block in rounds of gl_WorkGroupSize.x keys,
// one key per invocation; lanes holding the same digit are found with ballots
// (match_digit), and the first lane of each group adds the group's size to a shared
// 256-bin histogram. The histogram is written digit-major, hist[digit * num_blocks + block],
// so that one exclusive scan of `hist` yields every (digit, block) scatter base.
// Workgroup size is a specialization constant (a multiple of the subgroup size).
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#include "common.glsl"
#include "radix.glsl"
// @variant key64: KEY64=1

layout(local_size_x_id = 0) in;

layout(push_constant) uniform Push {
    uint shift;       // first key bit of this digit (0..63)
    uint bits;        // digit width, 1..8
    uint capacity;    // element count is clamped to this
    uint count_index; // element count is count_buf.v[count_index]
    uint block_keys;  // keys per workgroup
} pc;

layout(set = 0, binding = 0) readonly buffer CountBuf { uint v[]; } count_buf;
layout(set = 0, binding = 1) readonly buffer Keys { uint v[]; } keys;       // [n] low 32 key bits
#ifdef KEY64
layout(set = 0, binding = 2) readonly buffer KeysHi { uint v[]; } keys_hi;  // [n] high 32 key bits
#endif
layout(set = 0, binding = 3) writeonly buffer Hist { uint v[]; } hist;      // [256][num_blocks]

shared uint s_hist[RADIX];

uint key_digit(uint idx) {
#ifdef KEY64
    uint word = pc.shift < 32u ? keys.v[idx] : keys_hi.v[idx];
#else
    uint word = keys.v[idx];
#endif
    return (word >> (pc.shift & 31u)) & ((1u << pc.bits) - 1u);
}

void main() {
    uint n = min(count_buf.v[pc.count_index], pc.capacity);
    uint num_blocks = ceil_div(n, pc.block_keys);
    uint block = flat_workgroup_id();
    if (block >= num_blocks) {
        return;
    }
    uint wg = gl_WorkGroupSize.x;
    uint t = gl_LocalInvocationID.x;
    for (uint i = t; i < RADIX; i += wg) {
        s_hist[i] = 0u;
    }
    barrier();
    uint start = block * pc.block_keys;
    uint end = min(start + pc.block_keys, n);
    for (uint base = start; base < end; base += wg) {
        uint idx = base + t;
        bool valid = idx < end;
        uint d = valid ? key_digit(idx) : 0u;
        uvec4 peers = match_digit(d, valid, pc.bits);
        if (valid && subgroupBallotExclusiveBitCount(peers) == 0u) {
            atomicAdd(s_hist[d], subgroupBallotBitCount(peers));
        }
    }
    barrier();
    for (uint i = t; i < RADIX; i += wg) {
        hist.v[i * num_blocks + block] = s_hist[i];
    }
}
