#version 450
// Device FMA ceiling for benchmarks: one invocation runs `iters` rounds of 8 independent
// vec4 FMA chains (enough independent work to hide FMA latency), 256 invocations per
// workgroup, and writes one sum so the work is not optimised away. FLOPs per invocation:
// iters × 8 × 4 × 2.
layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint iters;
    float seed;
} pc;

layout(set = 0, binding = 0) writeonly buffer Sums { float v[]; } sums;  // [invocations]

void main() {
    float s = pc.seed + float(gl_GlobalInvocationID.x) * 1e-7;
    vec4 a0 = vec4(s), a1 = vec4(s + 0.1), a2 = vec4(s + 0.2), a3 = vec4(s + 0.3);
    vec4 a4 = vec4(s + 0.4), a5 = vec4(s + 0.5), a6 = vec4(s + 0.6), a7 = vec4(s + 0.7);
    vec4 b = vec4(0.9999), c = vec4(1e-4);
    for (uint i = 0u; i < pc.iters; i++) {
        a0 = fma(a0, b, c);
        a1 = fma(a1, b, c);
        a2 = fma(a2, b, c);
        a3 = fma(a3, b, c);
        a4 = fma(a4, b, c);
        a5 = fma(a5, b, c);
        a6 = fma(a6, b, c);
        a7 = fma(a7, b, c);
    }
    vec4 t = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
    sums.v[gl_GlobalInvocationID.x] = t.x + t.y + t.z + t.w;
}
