#version 450
// Radix sort, pass 2 of each digit: one workgroup moves one block of pc.block_keys
// key-value pairs to their stable positions for the current 8-bit digit.
// Each subgroup owns a contiguous slice of the block (the whole block when the workgroup
// is one subgroup) and walks it in rounds of gl_SubgroupSize keys, one per lane. Lanes
// with equal digits are matched with ballots; a lane's rank among its peers (lower lanes
// first) plus the subgroup's running counter for that digit gives its destination, and
// the last peer advances the counter. Counters start at the scanned histogram entry of
// (digit, block); with several subgroups a counting pre-pass offsets each subgroup by the
// digits of the slices before it, so order is preserved across subgroups too.
// Shared memory: 256 counters per subgroup, at most 8 subgroups per workgroup.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#include "common.glsl"
#include "radix.glsl"
// @variant key64: KEY64=1
// @variant lanes: LANE_COUNTERS=1
// @variant key64_lanes: KEY64=1 LANE_COUNTERS=1
//
// LANE_COUNTERS (for CPU devices): invocation t owns a contiguous chunk of the block and a
// column of a 256 × WG counter table. It counts its chunk's digits, the table is scanned in
// (digit, invocation) order on top of the block's scatter bases, and it then places its
// pairs serially: stable, with no ballots and no atomics. Shared memory: 256 × WG u32.

layout(local_size_x_id = 0) in;

layout(push_constant) uniform Push {
    uint shift;       // first key bit of this digit (0..63)
    uint bits;        // digit width, 1..8
    uint capacity;    // element count is clamped to this
    uint count_index; // element count is count_buf.v[count_index]
    uint block_keys;  // keys per workgroup
} pc;

layout(set = 0, binding = 0) readonly buffer CountBuf { uint v[]; } count_buf;
layout(set = 0, binding = 1) readonly buffer Offsets { uint v[]; } offsets;   // [256][num_blocks] scanned hist
layout(set = 0, binding = 2) readonly buffer KeysIn { uint v[]; } keys_in;    // [n]
layout(set = 0, binding = 3) readonly buffer ValsIn { uint v[]; } vals_in;    // [n]
layout(set = 0, binding = 4) writeonly buffer KeysOut { uint v[]; } keys_out; // [n]
layout(set = 0, binding = 5) writeonly buffer ValsOut { uint v[]; } vals_out; // [n]
#ifdef KEY64
layout(set = 0, binding = 6) readonly buffer KeysHiIn { uint v[]; } keys_hi_in;    // [n]
layout(set = 0, binding = 7) writeonly buffer KeysHiOut { uint v[]; } keys_hi_out; // [n]
#endif

const uint MAX_SUBGROUPS = 8u;
#ifdef LANE_COUNTERS
const uint MAX_LANES = 16u;
shared uint s_count[RADIX * MAX_LANES];
#else
shared uint s_count[RADIX * MAX_SUBGROUPS];
#endif

uint digit_of(uint lo, uint hi) {
    uint word = pc.shift < 32u ? lo : hi;
    return (word >> (pc.shift & 31u)) & ((1u << pc.bits) - 1u);
}

uint hi_key(uint idx) {
#ifdef KEY64
    return keys_hi_in.v[idx];
#else
    return 0u;
#endif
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
    bool need_hi = pc.shift >= 32u;
    uint start = block * pc.block_keys;
    uint end = min(start + pc.block_keys, n);
#ifdef LANE_COUNTERS
    for (uint i = t; i < RADIX * wg; i += wg) {
        s_count[i] = 0u;
    }
    barrier();
    uint chunk = ceil_div(end - start, wg);
    uint my_start = min(start + t * chunk, end);
    uint my_end = min(my_start + chunk, end);
    for (uint idx = my_start; idx < my_end; idx++) {
        s_count[digit_of(keys_in.v[idx], need_hi ? hi_key(idx) : 0u) * wg + t] += 1u;
    }
    barrier();
    for (uint d = t; d < RADIX; d += wg) {
        uint run = offsets.v[d * num_blocks + block];
        for (uint l = 0u; l < wg; l++) {
            uint c = s_count[d * wg + l];
            s_count[d * wg + l] = run;
            run += c;
        }
    }
    barrier();
    for (uint idx = my_start; idx < my_end; idx++) {
        uint key = keys_in.v[idx];
        uint key_hi = hi_key(idx);
        uint slot = digit_of(key, key_hi) * wg + t;
        uint dst = s_count[slot];
        s_count[slot] = dst + 1u;
        keys_out.v[dst] = key;
        vals_out.v[dst] = vals_in.v[idx];
#ifdef KEY64
        keys_hi_out.v[dst] = key_hi;
#endif
    }
#else
    uint nsg = gl_NumSubgroups;
    uint sg = gl_SubgroupID;
    uint lane = gl_SubgroupInvocationID;
    uint sgsize = gl_SubgroupSize;
    uint slice = ceil_div(ceil_div(pc.block_keys, nsg), sgsize) * sgsize;
    uint my_start = min(start + sg * slice, end);
    uint my_end = min(my_start + slice, end);
    uint counters = sg * RADIX;
    // Every subgroup walks the same number of rounds, the last block's short slices with
    // idle lanes: Mesa 25's lavapipe gives wrong results when the subgroups of one
    // workgroup leave a loop of subgroup barriers and ballots at different rounds.
    uint rounds = slice / sgsize;

    if (nsg == 1u) {
        for (uint d = t; d < RADIX; d += wg) {
            s_count[d] = offsets.v[d * num_blocks + block];
        }
    } else {
        for (uint i = t; i < RADIX * nsg; i += wg) {
            s_count[i] = 0u;
        }
        barrier();
        for (uint r = 0u; r < rounds; r++) {
            uint idx = my_start + r * sgsize + lane;
            bool valid = idx < my_end;
            uint d = valid ? digit_of(keys_in.v[idx], need_hi ? hi_key(idx) : 0u) : 0u;
            uvec4 peers = match_digit(d, valid, pc.bits);
            if (valid && subgroupBallotExclusiveBitCount(peers) == 0u) {
                atomicAdd(s_count[counters + d], subgroupBallotBitCount(peers));
            }
        }
        barrier();
        for (uint d = t; d < RADIX; d += wg) {
            uint run = offsets.v[d * num_blocks + block];
            for (uint s = 0u; s < nsg; s++) {
                uint c = s_count[s * RADIX + d];
                s_count[s * RADIX + d] = run;
                run += c;
            }
        }
    }
    barrier();

    for (uint r = 0u; r < rounds; r++) {
        uint idx = my_start + r * sgsize + lane;
        bool valid = idx < my_end;
        uint key = valid ? keys_in.v[idx] : 0u;
        uint key_hi = valid ? hi_key(idx) : 0u;
        uint d = valid ? digit_of(key, key_hi) : 0u;
        uvec4 peers = match_digit(d, valid, pc.bits);
        uint rank = subgroupBallotExclusiveBitCount(peers);
        uint dst = valid ? s_count[counters + d] + rank : 0u;
        subgroupBarrier();
        if (valid && rank + 1u == subgroupBallotBitCount(peers)) {
            s_count[counters + d] = dst + 1u;
        }
        subgroupBarrier();
        if (valid) {
            keys_out.v[dst] = key;
            vals_out.v[dst] = vals_in.v[idx];
#ifdef KEY64
            keys_hi_out.v[dst] = key_hi;
#endif
        }
    }
#endif
}
