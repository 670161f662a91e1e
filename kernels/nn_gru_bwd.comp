#version 450
// GRU cell backward (gates r, z, n as in nn_gru): from gi, gh, h and dh' per (row, unit),
// recompute r, z, n and write the gradients of the two affine terms,
// d gi = (da_r, da_z, da_n), d gh = (da_r, da_z, r · da_n) with da_n = dh' (1 − z)(1 − n²),
// da_z = dh' (h − n) z (1 − z), da_r = da_n gh_n r (1 − r), and the direct part of dh,
// dh' · z (added to dh with `accumulate`). The GEMM parts (through W_ih, W_hh) follow as
// GEMMs. One invocation per (row, unit), 256 per workgroup, 2D grid; each writes only its
// own entries.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint rows;
    uint hidden;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) readonly buffer Gi { float v[]; } gi;      // [rows][3H]
layout(set = 0, binding = 1) readonly buffer Gh { float v[]; } gh;      // [rows][3H]
layout(set = 0, binding = 2) readonly buffer H { float v[]; } h;        // [rows][H]
layout(set = 0, binding = 3) readonly buffer Dout { float v[]; } dout;  // [rows][H]
layout(set = 0, binding = 4) writeonly buffer Dgi { float v[]; } dgi;   // [rows][3H]
layout(set = 0, binding = 5) writeonly buffer Dgh { float v[]; } dgh;   // [rows][3H]
layout(set = 0, binding = 6) buffer Dh { float v[]; } dh;               // [rows][H]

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
    uint H = pc.hidden;
    float r = sigmoid(gi.v[g] + gh.v[g]);
    float z = sigmoid(gi.v[g + H] + gh.v[g + H]);
    float ghn = gh.v[g + 2u * H];
    float n = tanh(gi.v[g + 2u * H] + r * ghn);
    float d = dout.v[i];
    float dan = d * (1.0 - z) * (1.0 - n * n);
    float daz = d * (h.v[i] - n) * z * (1.0 - z);
    float dar = dan * ghn * r * (1.0 - r);
    dgi.v[g] = dar;
    dgi.v[g + H] = daz;
    dgi.v[g + 2u * H] = dan;
    dgh.v[g] = dar;
    dgh.v[g + H] = daz;
    dgh.v[g + 2u * H] = r * dan;
    float v = d * z;
    if (pc.accumulate != 0u) {
        v += dh.v[i];
    }
    dh.v[i] = v;
}
