#version 450
// Backward of nn_reparam: dμ = Σ dy, d s = Σ dy · a · exp(a · s) · ε over the outputs that
// read each (μ, s) entry (every row when row_stride is 0, else the one row), ε recomputed
// from the seed. Gather form: one invocation per gradient entry (d of them when
// broadcasting, rows · d otherwise), 64 per workgroup; dμ and d s may be one buffer
// (posterior rows), each entry written by one invocation. With `accumulate` both are added to.
// With `word_at` set (not NO_WORD) the seed is word word_at of the run-time table `words`;
// a slot-major batch of `images` reads each image's seed and ε, and shares (μ, s) or not,
// as nn_reparam does.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint rows;
    uint d;
    uint row_stride;
    uint mu_off;
    uint ls_off;
    float a;
    uint seed;
    uint accumulate;
    uint word_at;
    uint images;      // >= 1
    uint word_stride;
    uint shared_mu; // the images share (μ, s)
} pc;

layout(set = 0, binding = 0) readonly buffer Ls { float v[]; } ls;
layout(set = 0, binding = 1) readonly buffer Dy { float v[]; } dy;  // [rows][d]
layout(set = 0, binding = 2) buffer Dmu { float v[]; } dmu;
layout(set = 0, binding = 3) buffer Dls { float v[]; } dls;
layout(set = 0, binding = 4) readonly buffer Words { uint v[]; } words;

const uint NO_WORD = 0xffffffffu;

void main() {
    uint seed = pc.seed;
    if (pc.word_at != NO_WORD && pc.images == 1u) {
        seed = words.v[pc.word_at];
    }
    uint t = flat_workgroup_id() * 64u + gl_LocalInvocationID.x;
    // The entries: one row broadcast, each image's own rows (shared), or every row.
    uint grows = pc.row_stride == 0u ? 1u : (pc.shared_mu != 0u ? pc.rows / pc.images : pc.rows);
    if (t >= grows * pc.d) {
        return;
    }
    uint r0 = t / pc.d, j = t - r0 * pc.d;
    uint base = r0 * pc.row_stride + j;
    float scale = pc.a * exp(pc.a * ls.v[base + pc.ls_off]);
    float sm = 0.0, sl = 0.0;
    // The outputs reading this entry: every row, local row r0 of every image (rows
    // r0 · images.. of the slot-major batch), or row r0.
    uint first = pc.row_stride == 0u ? 0u : (pc.shared_mu != 0u ? r0 * pc.images : r0);
    uint count = pc.row_stride == 0u ? pc.rows : (pc.shared_mu != 0u ? pc.images : 1u);
    for (uint r = first; r < first + count; r++) {
        uint lr = r / pc.images;
        uint sd = seed;
        if (pc.word_at != NO_WORD && pc.images != 1u) {
            sd = words.v[pc.word_at + (r - lr * pc.images) * pc.word_stride];
        }
        float g = dy.v[r * pc.d + j];
        sm += g;
        sl += g * scale * nn_normal(sd, lr * pc.d + j);
    }
    if (pc.accumulate != 0u) {
        sm += dmu.v[base + pc.mu_off];
        sl += dls.v[base + pc.ls_off];
    }
    dmu.v[base + pc.mu_off] = sm;
    dls.v[base + pc.ls_off] = sl;
}
