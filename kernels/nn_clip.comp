#version 450
// The ∞-norm for gradient clipping: the largest |g| of one gradient tensor is merged into
// norm[0] with an atomic max on the float's bits (non-negative floats order like their bit
// patterns; NaN bits rank above +∞, so a NaN gradient shows as a NaN norm). The scaling
// itself happens in adam.comp (its max_norm), so it costs no second pass. One invocation
// per element, 256 per workgroup, 2D grid; each workgroup reduces its 256 values in shared
// memory first and issues one atomic.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint n;
} pc;

layout(set = 0, binding = 0) readonly buffer G { float v[]; } g;        // [n]
layout(set = 0, binding = 1) buffer Norm { uint v[]; } norm;   // [1]: float bits

shared uint s_max[256];

void main() {
    uint t = gl_LocalInvocationID.x;
    uint i = flat_workgroup_id() * 256u + t;
    s_max[t] = i < pc.n ? floatBitsToUint(abs(g.v[i])) : 0u;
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
