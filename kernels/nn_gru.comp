#version 450
// GRU cell (PyTorch GRUCell, gates r, z, n in that order) from precomputed affine terms
// gi = x W_ihᵀ + b_ih and gh = h W_hhᵀ + b_hh ([rows][3H] each, two GEMMs):
// r = σ(gi_r + gh_r), z = σ(gi_z + gh_z), n = tanh(gi_n + r · gh_n), h' = (1 − z) n + z h.
// One invocation per (row, unit), 256 per workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint rows;
    uint hidden;
} pc;

layout(set = 0, binding = 0) readonly buffer Gi { float v[]; } gi;  // [rows][3H]
layout(set = 0, binding = 1) readonly buffer Gh { float v[]; } gh;  // [rows][3H]
layout(set = 0, binding = 2) readonly buffer H { float v[]; } h;    // [rows][H]
layout(set = 0, binding = 3) writeonly buffer Out { float v[]; } out_h; // [rows][H]

float sigmoid(float v) {
    return 1.0 / (1.0 + exp(-v));
}

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.rows * pc.hidden) {
        return;
    }
    uint row = i / pc.hidden, u = i - row * pc.hidden;
    uint g = row * 3u * pc.hidden + u;
    float r = sigmoid(gi.v[g] + gh.v[g]);
    float z = sigmoid(gi.v[g + pc.hidden] + gh.v[g + pc.hidden]);
    float n = tanh(gi.v[g + 2u * pc.hidden] + r * gh.v[g + 2u * pc.hidden]);
    out_h.v[i] = (1.0 - z) * n + z * h.v[i];
}
