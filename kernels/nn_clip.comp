#version 450
// The ∞-norm for gradient clipping: the largest |g| of one gradient tensor is merged into
// norm[0] with an atomic max on the float's bits (non-negative floats order like their bit
// patterns; NaN bits rank above +∞, so a NaN gradient shows as a NaN norm). The scaling
// itself happens in adam.comp (its max_norm), so it costs no second pass. One invocation
// reads CLIP_PER_INVOCATION elements 256 apart; one workgroup (256 invocations, 2D grid)
// covers 256 · CLIP_PER_INVOCATION consecutive elements, reduces them in shared memory and
// issues one atomic. Looping in the invocation means 16× fewer workgroups and barrier
// rounds than one element each, which is what a reduction costs on CPU devices.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint n;
} pc;

layout(set = 0, binding = 0) readonly buffer G { float v[]; } g;        // [n]
layout(set = 0, binding = 1) buffer Norm { uint v[]; } norm;   // [1]: float bits

shared uint s_max[256];

// Mirrored by CLIP_PER_INVOCATION in engine/src/gold/train.rs.
const uint CLIP_PER_INVOCATION = 16u;

void main() {
    uint t = gl_LocalInvocationID.x;
    uint base = flat_workgroup_id() * 256u * CLIP_PER_INVOCATION + t;
    uint m = 0u;
    for (uint j = 0u; j < CLIP_PER_INVOCATION; j++) {
        uint i = base + 256u * j;
        if (i < pc.n) {
            m = max(m, floatBitsToUint(abs(g.v[i])));
        }
    }
    s_max[t] = m;
    barrier();
    for (uint s = 128u; s > 0u; s >>= 1u) {
        if (t < s) {
            s_max[t] = max(s_max[t], s_max[t + s]);
        }
        barrier();
    }
    if (t == 0u) {
        atomicMax(norm.v[0], s_max[0]);
    }
}
