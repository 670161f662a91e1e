#version 450
// Softmax along one axis of a tensor viewed as [outer][axis][inner] (inner contiguous):
// one invocation per line (outer × inner lines, 64 per workgroup), three sweeps along the
// axis (max, sum of exponentials, write). Modes: 0 softmax(scale · (x + g)), with g
// standard Gumbel noise from the counter hash of (seed, element index) when `gumbel` is
// set (Gumbel-softmax with τ = 1/scale; g = 0 gives the deterministic softmax(x/τ));
// 1 normalisation (x + eps) / Σ (x + eps) (slot attention's weighted mean). No shared memory.
// With `word_at` set (not NO_WORD), scale and seed are words word_at and word_at + 1 of
// the run-time table `words` (written before each run, so one recording serves every τ and
// draw); read once, before any branch. A batch of `images` laid out slot-major (outer row
// o is image o % images' row o / images): each image reads its words `word_stride` words
// after the previous one's and draws its noise by its own element index, as it would alone.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint outer;
    uint axis;
    uint inner;
    uint mode;
    float scale;
    float eps;
    uint gumbel;
    uint seed;
    uint word_at;
    uint images;      // >= 1
    uint word_stride;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;   // [outer][axis][inner]
layout(set = 0, binding = 1) writeonly buffer Y { float v[]; } y;  // same shape
layout(set = 0, binding = 2) readonly buffer Words { uint v[]; } words;

const uint NO_WORD = 0xffffffffu;
float g_scale;
uint g_seed;

// Element i, whose index within its image is li.
float value(uint i, uint li) {
    float v = x.v[i];
    if (pc.gumbel != 0u) {
        v += nn_gumbel(g_seed, li);
    }
    return g_scale * v;
}

void main() {
    g_scale = pc.scale;
    g_seed = pc.seed;
    if (pc.word_at != NO_WORD && pc.images == 1u) {
        g_scale = uintBitsToFloat(words.v[pc.word_at]);
        g_seed = words.v[pc.word_at + 1u];
    }
    uint line = flat_workgroup_id() * 64u + gl_LocalInvocationID.x;
    if (line >= pc.outer * pc.inner) {
        return;
    }
    uint o = line / pc.inner, in_ = line - o * pc.inner;
    uint base = o * pc.axis * pc.inner + in_;
    uint lbase = (o / pc.images) * pc.axis * pc.inner + in_;
    if (pc.word_at != NO_WORD && pc.images != 1u) {
        uint w = pc.word_at + (o % pc.images) * pc.word_stride;
        g_scale = uintBitsToFloat(words.v[w]);
        g_seed = words.v[w + 1u];
    }
    if (pc.mode == 1u) {
        float s = 0.0;
        for (uint a = 0u; a < pc.axis; a++) {
            s += x.v[base + a * pc.inner] + pc.eps;
        }
        for (uint a = 0u; a < pc.axis; a++) {
            uint i = base + a * pc.inner;
            y.v[i] = (x.v[i] + pc.eps) / s;
        }
        return;
    }
    float mx = -3.402823466e38;
    for (uint a = 0u; a < pc.axis; a++) {
        mx = max(mx, value(base + a * pc.inner, lbase + a * pc.inner));
    }
    float s = 0.0;
    for (uint a = 0u; a < pc.axis; a++) {
        s += exp(value(base + a * pc.inner, lbase + a * pc.inner) - mx);
    }
    float inv = 1.0 / s;
    for (uint a = 0u; a < pc.axis; a++) {
        uint i = base + a * pc.inner;
        y.v[i] = exp(value(i, lbase + a * pc.inner) - mx) * inv;
    }
}
