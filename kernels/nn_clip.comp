#version 450
// Gradient clipping by the ∞-norm, in two passes over each gradient tensor. Mode 0: the
// largest |g| of the tensor is merged into norm[0] with an atomic max on the float's bits
// (non-negative floats order like their bit patterns; NaN bits rank above +∞, so a NaN
// gradient shows as a NaN norm). Mode 1: g ← g · min(1, max_norm / (norm[0] + 1e-6)), the
// rule of PyTorch's clip_grad_norm_. One invocation per element, 256 per workgroup, 2D
// grid; mode 0 reduces within the workgroup in shared memory (256 uints) first.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint n;
    uint mode;
    float max_norm;
} pc;

layout(set = 0, binding = 0) buffer G { float v[]; } g;        // [n]
layout(set = 0, binding = 1) buffer Norm { uint v[]; } norm;   // [1]: float bits

shared uint s_max[256];

void main() {
    uint t = gl_LocalInvocationID.x;
    uint i = flat_workgroup_id() * 256u + t;
    if (pc.mode == 0u) {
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
        return;
    }
    if (i >= pc.n) {
        return;
    }
    float total = uintBitsToFloat(norm.v[0]);
    float coef = pc.max_norm / (total + 1e-6);
    if (coef < 1.0) {
        g.v[i] *= coef;
    }
}
