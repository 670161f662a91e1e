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
// @variant lanes: LANE_COUNTERS=1
// @variant key64_lanes: KEY64=1 LANE_COUNTERS=1
//
// LANE_COUNTERS (for CPU devices, where a workgroup runs on one core as SIMD lanes):
// invocation t instead counts a contiguous chunk of the block serially into its own
// column of a 256 × WG counter table (no ballots, no atomics), and the columns are summed.
// Shared memory: 256 × WG u32 (WG ≤ 16).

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

#ifdef LANE_COUNTERS
const uint MAX_LANES = 16u;
shared uint s_hist[RADIX * MAX_LANES];
#else
shared uint s_hist[RADIX];
#endif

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
#ifdef LANE_COUNTERS
    for (uint i = t; i < RADIX * wg; i += wg) {
        s_hist[i] = 0u;
    }
    barrier();
    uint start = block * pc.block_keys;
    uint end = min(start + pc.block_keys, n);
    uint chunk = ceil_div(end - start, wg);
    uint my_end = min(start + (t + 1u) * chunk, end);
    for (uint idx = start + t * chunk; idx < my_end; idx++) {
        s_hist[key_digit(idx) * wg + t] += 1u;
    }
    barrier();
    for (uint d = t; d < RADIX; d += wg) {
        uint sum = 0u;
        for (uint l = 0u; l < wg; l++) {
            sum += s_hist[d * wg + l];
        }
        hist.v[d * num_blocks + block] = sum;
    }
#else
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
#endif
}
