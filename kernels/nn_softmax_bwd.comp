#version 450
// Backward of nn_softmax along one axis of [outer][axis][inner], one invocation per line
// (64 per workgroup). Mode 0, y = softmax(scale · (x + g)) (g the forward's Gumbel noise,
// which y already holds, so the sampled and deterministic modes share this):
// dx = scale · y · (dy − Σ y dy). Mode 1, y = (x + eps)/s with s = Σ (x + eps):
// dx = (dy − Σ y dy)/s, s recomputed from x. With `accumulate` dx is added to. With
// `word_at` set (not NO_WORD) scale is word word_at of the run-time table `words`, in a
// slot-major batch of `images` the word of outer row o's image o % images.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    uint outer;
    uint axis;
    uint inner;
    uint mode;
    float scale;
    float eps;
    uint accumulate;
    uint word_at;
    uint images;      // >= 1
    uint word_stride;
} pc;

layout(set = 0, binding = 0) readonly buffer X { float v[]; } x;    // [outer][axis][inner], mode 1
layout(set = 0, binding = 1) readonly buffer Y { float v[]; } y;    // forward output
layout(set = 0, binding = 2) readonly buffer Dy { float v[]; } dy;  // same shape
layout(set = 0, binding = 3) buffer Dx { float v[]; } dx;           // same shape
layout(set = 0, binding = 4) readonly buffer Words { uint v[]; } words;

const uint NO_WORD = 0xffffffffu;

void main() {
    float scale = pc.scale;
    if (pc.word_at != NO_WORD && pc.images == 1u) {
        scale = uintBitsToFloat(words.v[pc.word_at]);
    }
    uint line = flat_workgroup_id() * 64u + gl_LocalInvocationID.x;
    if (line >= pc.outer * pc.inner) {
        return;
    }
    uint o = line / pc.inner, in_ = line - o * pc.inner;
    uint base = o * pc.axis * pc.inner + in_;
    if (pc.word_at != NO_WORD && pc.images != 1u) {
        scale = uintBitsToFloat(words.v[pc.word_at + (o % pc.images) * pc.word_stride]);
    }
    float dot_ = 0.0, s = 0.0;
    for (uint a = 0u; a < pc.axis; a++) {
        uint i = base + a * pc.inner;
        dot_ += y.v[i] * dy.v[i];
        if (pc.mode == 1u) {
            s += x.v[i] + pc.eps;
        }
    }
    for (uint a = 0u; a < pc.axis; a++) {
        uint i = base + a * pc.inner;
        float v = pc.mode == 1u ? (dy.v[i] - dot_) / s : scale * y.v[i] * (dy.v[i] - dot_);
        if (pc.accumulate != 0u) {
            v += dx.v[i];
        }
        dx.v[i] = v;
    }
}
