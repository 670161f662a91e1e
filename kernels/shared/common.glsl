// Helpers shared by every kernel. Included after #version and the extensions.

// Workgroups of one logical dispatch are laid out as a 2D grid (x ≤ 32768) so that more
// than maxComputeWorkGroupCount[0] = 65535 (the guaranteed minimum) groups can be used.
uint flat_workgroup_id() {
    return gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x;
}

uint ceil_div(uint a, uint b) {
    return (a + b - 1u) / b;
}

// a / b for b ≥ 1 through a float division corrected to the exact quotient: CPU devices
// have no vector integer division and run `/` lane by lane. The float quotient is within a
// few units of the true one (a few units of a's rounding for a ≥ 2^24), and the remainder
// steps it to the exact value.
uint div_small(uint a, uint b) {
    uint q = uint(float(a) / float(b));
    int r = int(a) - int(q * b);
    while (r < 0) {
        q -= 1u;
        r += int(b);
    }
    while (r >= int(b)) {
        q += 1u;
        r -= int(b);
    }
    return q;
}

// Element count of scan level `level` for a base count: each level holds one sum per block.
uint level_count(uint n, uint level, uint block) {
    for (uint i = 0u; i < level; i++) {
        n = ceil_div(n, block);
    }
    return n;
}
