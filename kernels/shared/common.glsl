// Helpers shared by every kernel. Included after #version and the extensions.

// Workgroups of one logical dispatch are laid out as a 2D grid (x ≤ 32768) so that more
// than maxComputeWorkGroupCount[0] = 65535 (the guaranteed minimum) groups can be used.
uint flat_workgroup_id() {
    return gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x;
}

uint ceil_div(uint a, uint b) {
    return (a + b - 1u) / b;
}

// Element count of scan level `level` for a base count: each level holds one sum per block.
uint level_count(uint n, uint level, uint block) {
    for (uint i = 0u; i < level; i++) {
        n = ceil_div(n, block);
    }
    return n;
}
