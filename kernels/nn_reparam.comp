#version 450
// Reparameterised Gaussian samples y = μ + exp(a · s) · ε for n = rows · d outputs, ε the
// standard normal nn_normal(seed, i). Row r, column j read μ at r · row_stride + j + mu_off
// and s at r · row_stride + j + ls_off: row_stride 0 broadcasts one (μ, log σ) row to every
// row (a = 1: GOLD's s_ext⁰, γ⁰ priors), row_stride 2d with offsets 0 and d reads posterior
// rows (μ, log σ²) (a = ½). One invocation per output, 256 per workgroup, 2D grid.
// With `word_at` set (not NO_WORD) the seed is word word_at of the run-time table `words`.
// A batch of `images` laid out slot-major (row r is image r % images' row r / images):
// each image reads its seed `word_stride` words after the previous one's and draws ε by
// its own element index, so the batch samples what its images would one by one. With
// `shared` the images share (μ, s) (a prior: row r reads row r / images), else each row
// reads its own (a posterior).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint rows;
    uint d;
    uint row_stride;
    uint mu_off;
    uint ls_off;
    float a;
    uint seed;
    uint word_at;
    uint images;      // >= 1
    uint word_stride;
    uint shared_mu; // the images share (μ, s)
} pc;

layout(set = 0, binding = 0) readonly buffer Mu { float v[]; } mu;
layout(set = 0, binding = 1) readonly buffer Ls { float v[]; } ls;
layout(set = 0, binding = 2) writeonly buffer Y { float v[]; } y;  // [rows][d]
layout(set = 0, binding = 3) readonly buffer Words { uint v[]; } words;

const uint NO_WORD = 0xffffffffu;

void main() {
    uint seed = pc.seed;
    if (pc.word_at != NO_WORD && pc.images == 1u) {
        seed = words.v[pc.word_at];
    }
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.rows * pc.d) {
        return;
    }
    uint r = i / pc.d, j = i - r * pc.d;
    // The image's own row, and the row of (μ, s) it reads.
    uint lr = r / pc.images;
    if (pc.word_at != NO_WORD && pc.images != 1u) {
        seed = words.v[pc.word_at + (r - lr * pc.images) * pc.word_stride];
    }
    uint base = (pc.shared_mu != 0u ? lr : r) * pc.row_stride + j;
    y.v[i] = mu.v[base + pc.mu_off] + exp(pc.a * ls.v[base + pc.ls_off]) * nn_normal(seed, lr * pc.d + j);
}
