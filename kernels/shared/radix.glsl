// Digit extraction and in-subgroup digit matching for the LSD radix sort.
// Requires GL_KHR_shader_subgroup_ballot.

const uint RADIX = 256u;
const uint RADIX_BITS = 8u;

// Lanes of this subgroup whose (valid) digit equals ours, as a ballot mask; empty when
// this lane holds no key. One ballot per digit bit: works for any subgroup size ≤ 128.
uvec4 match_digit(uint digit, bool valid, uint bits) {
    uvec4 m = subgroupBallot(valid);
    for (uint b = 0u; b < bits; b++) {
        bool bit = ((digit >> b) & 1u) != 0u;
        uvec4 bb = subgroupBallot(bit);
        m &= bit ? bb : ~bb;
    }
    return valid ? m : uvec4(0u);
}
