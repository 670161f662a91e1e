#version 450
// 3D identity regulariser (SPEC §1.3), loss and gradient: one workgroup (64 invocations)
// per sampled Gaussian i. The workgroup stages the features of i and of its k nearest
// neighbours (indices from the host's kd-tree) in shared memory, computes every vector's
// class probabilities p = softmax_c(cos(f, e_c)) over the C codebook rows, the term
// Σ_j Σ_c p_ic (log(p_ic + ε) − log(p_jc + ε)), and its gradient back through the softmax
// and the cosines, added (scaled by λ_3D / (m k)) to the feature gradients of i and of each
// neighbour with f32 atomics (neighbour lists overlap). One invocation handles one
// (vector, code) pair or one channel at a time. Writes the workgroup's unscaled term to
// partial[wg] for reporting. Variant `cas`: compare-and-swap adds.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
// @variant cas: ATOMIC_CAS=1
#include "atomics.glsl"

layout(local_size_x = 64) in;

const uint MAX_VEC = 11u;     // the sample and up to 10 neighbours
const uint MAX_CODES = 128u;
const uint MAX_DIM = 128u;
const float EPS_LOG = 1e-10;  // inside the logs (SPEC §1.3)
const float EPS_NORM = 1e-8;  // cosine of a zero vector is 0

layout(push_constant) uniform Push {
    uint samples;   // m
    uint k;         // neighbours per sample
    uint codes;     // C
    uint channels;  // D (or C coefficients in span mode)
    float scale;    // λ_3D / (m k)
} pc;

layout(set = 0, binding = 0) readonly buffer Features { float v[]; } features;  // [N][D]
layout(set = 0, binding = 1) readonly buffer Codebook { float v[]; } codebook;  // [C][D]
layout(set = 0, binding = 2) readonly buffer Indices { uint v[]; } indices;     // [m][1 + k]
layout(set = 0, binding = 3) buffer Grads { GRAD_T v[]; } grads;                // [N][D]
layout(set = 0, binding = 4) writeonly buffer Partial { float v[]; } partial;   // [m]

shared float s_f[MAX_VEC * MAX_DIM];
shared float s_z[MAX_VEC * MAX_CODES];   // cosines
shared float s_p[MAX_VEC * MAX_CODES];   // probabilities
shared float s_g[MAX_VEC * MAX_CODES];   // ∂L/∂p, then ∂L/∂z
shared float s_norm[MAX_VEC];
shared float s_cnorm[MAX_CODES];
shared float s_red[64];

void main() {
    uint s = flat_workgroup_id();
    uint lid = gl_LocalInvocationID.x;
    if (s >= pc.samples) {
        return;
    }
    uint nv = pc.k + 1u, C = pc.codes, D = pc.channels;
    for (uint t = lid; t < nv * D; t += 64u) {
        uint v = t / D, d = t % D;
        s_f[v * MAX_DIM + d] = features.v[indices.v[s * nv + v] * D + d];
    }
    for (uint c = lid; c < C; c += 64u) {
        float n2 = 0.0;
        for (uint d = 0u; d < D; d++) {
            float e = codebook.v[c * D + d];
            n2 += e * e;
        }
        s_cnorm[c] = max(sqrt(n2), EPS_NORM);
    }
    barrier();
    for (uint v = lid; v < nv; v += 64u) {
        float n2 = 0.0;
        for (uint d = 0u; d < D; d++) {
            n2 += s_f[v * MAX_DIM + d] * s_f[v * MAX_DIM + d];
        }
        s_norm[v] = max(sqrt(n2), EPS_NORM);
    }
    barrier();
    for (uint t = lid; t < nv * C; t += 64u) {
        uint v = t / C, c = t % C;
        float dot = 0.0;
        for (uint d = 0u; d < D; d++) {
            dot += s_f[v * MAX_DIM + d] * codebook.v[c * D + d];
        }
        s_z[v * MAX_CODES + c] = dot / (s_norm[v] * s_cnorm[c]);
    }
    barrier();
    // Softmax over codes, one vector per invocation.
    for (uint v = lid; v < nv; v += 64u) {
        float mx = -1e30;
        for (uint c = 0u; c < C; c++) mx = max(mx, s_z[v * MAX_CODES + c]);
        float sum = 0.0;
        for (uint c = 0u; c < C; c++) sum += exp(s_z[v * MAX_CODES + c] - mx);
        for (uint c = 0u; c < C; c++) s_p[v * MAX_CODES + c] = exp(s_z[v * MAX_CODES + c] - mx) / sum;
    }
    barrier();
    // The term and ∂L/∂p (scaled), one code per invocation (row 0 is the sample, rows 1..
    // its neighbours).
    float term = 0.0;
    for (uint c = lid; c < C; c += 64u) {
        float p0 = s_p[c];
        float l0 = log(p0 + EPS_LOG);
        float g0 = 0.0;
        for (uint j = 1u; j < nv; j++) {
            float pj = s_p[j * MAX_CODES + c];
            float lj = log(pj + EPS_LOG);
            term += p0 * (l0 - lj);
            g0 += l0 - lj + p0 / (p0 + EPS_LOG);
            s_g[j * MAX_CODES + c] = -p0 / (pj + EPS_LOG) * pc.scale;
        }
        s_g[c] = g0 * pc.scale;
    }
    s_red[lid] = term;
    barrier();
    for (uint w = 32u; w > 0u; w >>= 1u) {
        if (lid < w) s_red[lid] += s_red[lid + w];
        barrier();
    }
    if (lid == 0u) partial.v[s] = s_red[0];
    // Softmax backward, one vector per invocation: ∂L/∂z_c = p_c (g_c − Σ_c' p_c' g_c').
    for (uint v = lid; v < nv; v += 64u) {
        float pg = 0.0;
        for (uint c = 0u; c < C; c++) pg += s_p[v * MAX_CODES + c] * s_g[v * MAX_CODES + c];
        for (uint c = 0u; c < C; c++) {
            s_g[v * MAX_CODES + c] = s_p[v * MAX_CODES + c] * (s_g[v * MAX_CODES + c] - pg);
        }
    }
    barrier();
    // ∂L/∂f_vd = Σ_c ∂L/∂z_vc (e_cd / (|e_c| |f_v|) − z_vc f_vd / |f_v|²).
    for (uint t = lid; t < nv * D; t += 64u) {
        uint v = t / D, d = t % D;
        float f = s_f[v * MAX_DIM + d];
        float nf = s_norm[v];
        float g = 0.0;
        for (uint c = 0u; c < C; c++) {
            float gz = s_g[v * MAX_CODES + c];
            g += gz * (codebook.v[c * D + d] / (s_cnorm[c] * nf) - s_z[v * MAX_CODES + c] * f / (nf * nf));
        }
        ATOMIC_ADD(grads, indices.v[s * nv + v] * D + d, g);
    }
}
