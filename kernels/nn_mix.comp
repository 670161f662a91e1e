#version 450
// The decoder's mixture of slot outputs and its two gradients, for K slots' rows x
// [K, N, ldx] (a row of F features, then ldx − F values the mixture skips: GOLD's alpha
// logit) under weights w [K, N] (the masks):
//   mode 0:  y[p, j]        (+)= Σ_k w[k, p] · x[k, p, j]      one invocation per (p, j)
//   mode 1:  dx[k, p, j]    (+)= w[k, p] · dy[p, j]            one invocation per (k, p, j)
//   mode 2:  dw[k, p]       (+)= Σ_j dy[p, j] · x[k, p, j]     one invocation per (k, p)
// for p < N, j < F. In modes 0 and 1 "y"/"dy" is the bound buffer `y`, x/dx `x`; `w`
// holds w (modes 0, 1) or dw (mode 2, written). Offsets place w and y inside larger
// tensors. A batched GEMM per patch did this with 1-row tiles: 7 of 64 lanes busy in the
// gemv variant, 15 of 16 tile rows idle in the others. 256 invocations per workgroup, 2D
// grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint slots;   // K
    uint n;       // N
    uint f;       // F
    uint ldx;     // row stride of x, ≥ F
    uint off_w;   // element offset of w[0, 0]
    uint mode;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) buffer W { float v[]; } w;  // [K, N] from off_w
layout(set = 0, binding = 1) buffer X { float v[]; } x;  // [K, N, ldx]
layout(set = 0, binding = 2) buffer Y { float v[]; } y;  // [N, F]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (pc.mode == 0u) {
        if (i >= pc.n * pc.f) {
            return;
        }
        uint p = i / pc.f, j = i % pc.f;
        float acc = pc.accumulate != 0u ? y.v[i] : 0.0;
        for (uint k = 0u; k < pc.slots; k++) {
            acc = fma(w.v[pc.off_w + k * pc.n + p], x.v[(k * pc.n + p) * pc.ldx + j], acc);
        }
        y.v[i] = acc;
    } else if (pc.mode == 1u) {
        if (i >= pc.slots * pc.n * pc.f) {
            return;
        }
        uint kp = i / pc.f, j = i % pc.f, p = kp % pc.n;
        uint xi = kp * pc.ldx + j;
        float v = w.v[pc.off_w + kp] * y.v[p * pc.f + j];
        x.v[xi] = pc.accumulate != 0u ? x.v[xi] + v : v;
    } else {
        if (i >= pc.slots * pc.n) {
            return;
        }
        uint p = i % pc.n;
        float acc = 0.0;
        for (uint j = 0u; j < pc.f; j++) {
            acc = fma(y.v[p * pc.f + j], x.v[i * pc.ldx + j], acc);
        }
        uint wi = pc.off_w + i;
        w.v[wi] = pc.accumulate != 0u ? w.v[wi] + acc : acc;
    }
}
