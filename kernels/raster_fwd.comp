#version 450
// Forward rasterization: one workgroup per 16×16 tile, one invocation per pixel.
// The tile's depth-sorted list (ranges[tile]) is walked in batches of 256 Gaussians: each
// invocation stages one Gaussian's index, 2D mean, conic, opacity and colour in shared
// memory (36 B × 256 = 9 KiB), then every pixel blends the batch front to back:
// alpha = min(0.99, o · exp(-½ dᵀ Σ⁻¹ d)), skipped below 1/255; a pixel stops before its
// transmittance would fall below 1e-4; the workgroup leaves the list when all its pixels
// have stopped. Identity features are read from global memory (never staged) and
// accumulated in registers (f16 with FEAT_F16), FEAT_CHUNK channels per walk of the list
// (a specialization constant: 16 on GPUs, all D on CPU devices): D channels take
// ceil(D / FEAT_CHUNK) walks, colour and alpha are written by the first. Outputs per
// pixel: colour (+ T · background), final transmittance, the end of its contributing
// list (one past the last intersection that contributed; the list start when none), and
// the D feature channels. On CPU devices with 8-lane subgroups (SUB_BCAST = 1), each
// subgroup takes the batch 8 Gaussians at a time: lane l reads Gaussian l's data and
// features once and every pixel gets them by subgroupBroadcast, because on llvmpipe a
// read at an address the compiler cannot prove uniform is a loop over the lanes
// (1.3–1.5× faster there); the 8 feature terms are summed in f32 before one add to the
// accumulator.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_vote : require
#include "common.glsl"
#include "gaussian.glsl"
#include "features.glsl"
// @variant f16: FEAT_F16=1

layout(local_size_x = 16, local_size_y = 16) in;

const uint BATCH = 256u;
layout(constant_id = 0) const uint FEAT_CHUNK = 16u; // channels per walk, set per device
// 1: blend through subgroup broadcasts (only set where subgroups have exactly SUB lanes)
layout(constant_id = 1) const uint SUB_BCAST = 0u;
const uint SUB = 8u;

layout(push_constant) uniform Push {
    vec4 background;  // rgb, unused w
    uint width;
    uint height;
    uint tiles_x;
    uint channels;    // D
} pc;

layout(set = 0, binding = 0) readonly buffer Ranges { uvec2 v[]; } ranges;        // [tiles]
layout(set = 0, binding = 1) readonly buffer Values { uint v[]; } values;         // [isects] Gaussian ids, sorted
layout(set = 0, binding = 2) readonly buffer Xy { float v[]; } xy;                // [N][2]
layout(set = 0, binding = 3) readonly buffer Conic { float v[]; } conic;          // [N][3]
layout(set = 0, binding = 4) readonly buffer Opacity { float v[]; } opacity;      // [N]
layout(set = 0, binding = 5) readonly buffer Rgb { float v[]; } rgb;              // [N][3]
layout(set = 0, binding = 6) readonly buffer Features { FEAT_T v[]; } features;   // [N][D]
layout(set = 0, binding = 7) writeonly buffer OutRgb { float v[]; } out_rgb;      // [H][W][3]
layout(set = 0, binding = 8) writeonly buffer OutT { float v[]; } out_t;          // [H][W]
layout(set = 0, binding = 9) writeonly buffer OutLast { uint v[]; } out_last;     // [H][W]
layout(set = 0, binding = 10) writeonly buffer OutFeatures { FEAT_T v[]; } out_features; // [H][W][D]

shared uint s_id[BATCH];
shared vec2 s_xy[BATCH];
shared vec4 s_conic_op[BATCH];
shared vec3 s_rgb[BATCH];
shared uint s_done;

// One step of the broadcast walk: Gaussian k0 + K, held by lane K, blended into this pixel;
// its weight goes to W (0 where it does not contribute or lies past the batch).
#define BLEND_STEP(K, W)                                                                 \
    {                                                                                    \
        vec2 g_xy = subgroupBroadcast(m_xy, K);                                          \
        vec4 co = subgroupBroadcast(m_co, K);                                            \
        vec3 g_rgb = subgroupBroadcast(m_rgb, K);                                        \
        W = 0.0;                                                                         \
        if (!done && k0 + K < n) {                                                       \
            vec2 d = g_xy - p;                                                           \
            float sigma = 0.5 * (co.x * d.x * d.x + co.z * d.y * d.y) + co.y * d.x * d.y; \
            float alpha = min(ALPHA_MAX, co.w * exp(-sigma));                            \
            if (sigma >= 0.0 && alpha >= ALPHA_MIN) {                                    \
                float next_T = T * (1.0 - alpha);                                        \
                if (next_T < T_MIN) {                                                    \
                    done = true;                                                         \
                } else {                                                                 \
                    W = alpha * T;                                                       \
                    T = next_T;                                                          \
                    last = start + k0 + K + 1u;                                          \
                }                                                                        \
            }                                                                            \
        }                                                                                \
        if (walk == 0u) {                                                                \
            C += W * g_rgb;                                                              \
        }                                                                                \
    }

void main() {
    uvec2 tile = gl_WorkGroupID.xy;
    uint lid = gl_LocalInvocationIndex;
    uvec2 pix = tile * TILE + gl_LocalInvocationID.xy;
    bool inside = pix.x < pc.width && pix.y < pc.height;
    vec2 p = vec2(pix) + 0.5;
    uvec2 range = ranges.v[tile.y * pc.tiles_x + tile.x];
    uint pidx = pix.y * pc.width + pix.x;
    uint D = pc.channels;
    uint walks = max(1u, ceil_div(D, FEAT_CHUNK));

    for (uint walk = 0u; walk < walks; walk++) {
        uint c0 = walk * FEAT_CHUNK;
        float T = 1.0;
        vec3 C = vec3(0.0);
        FEAT_T F[FEAT_CHUNK];
        for (uint c = 0u; c < FEAT_CHUNK; c++) {
            F[c] = FEAT_T(0.0);
        }
        uint last = range.x;
        bool done = !inside;
        for (uint start = range.x; start < range.y; start += BATCH) {
            barrier();
            if (lid == 0u) {
                s_done = 0u;
            }
            barrier();
            if (done) {
                atomicAdd(s_done, 1u);
            }
            uint j = start + lid;
            if (j < range.y) {
                uint g = values.v[j];
                s_id[lid] = g;
                s_xy[lid] = vec2(xy.v[2u * g], xy.v[2u * g + 1u]);
                s_conic_op[lid] = vec4(conic.v[3u * g], conic.v[3u * g + 1u], conic.v[3u * g + 2u], opacity.v[g]);
                s_rgb[lid] = vec3(rgb.v[3u * g], rgb.v[3u * g + 1u], rgb.v[3u * g + 2u]);
            }
            barrier();
            if (s_done == BATCH) {
                break;
            }
            uint n = min(BATCH, range.y - start);
            if (SUB_BCAST != 0u) {
                // Lane l of each subgroup reads Gaussian k0 + l once; every pixel gets it by
                // broadcast with a constant lane: one read loop over the lanes per 8
                // Gaussians instead of one per Gaussian.
                uint sl = gl_SubgroupInvocationID; // < SUB: the host sets SUB_BCAST only then
                for (uint k0 = 0u; k0 < n; k0 += SUB) {
                    if (subgroupAll(done)) {
                        break;
                    }
                    uint kk = min(k0 + sl, n - 1u);
                    vec2 m_xy = s_xy[kk];
                    vec4 m_co = s_conic_op[kk];
                    vec3 m_rgb = s_rgb[kk];
                    uint m_id = s_id[kk];
                    float w0, w1, w2, w3, w4, w5, w6, w7;
                    BLEND_STEP(0, w0)
                    BLEND_STEP(1, w1)
                    BLEND_STEP(2, w2)
                    BLEND_STEP(3, w3)
                    BLEND_STEP(4, w4)
                    BLEND_STEP(5, w5)
                    BLEND_STEP(6, w6)
                    BLEND_STEP(7, w7)
                    float wmax = max(max(max(w0, w1), max(w2, w3)), max(max(w4, w5), max(w6, w7)));
                    if (subgroupAny(wmax > 0.0)) {
                        uint fb = m_id * D + c0;
                        for (uint c = 0u; c < FEAT_CHUNK; c++) {
                            if (c0 + c < D) {
                                // Eight terms summed in f32, then rounded once to the accumulator's type.
                                float v = float(features.v[fb + c]);
                                float acc = float(F[c]);
                                acc += w0 * subgroupBroadcast(v, 0u);
                                acc += w1 * subgroupBroadcast(v, 1u);
                                acc += w2 * subgroupBroadcast(v, 2u);
                                acc += w3 * subgroupBroadcast(v, 3u);
                                acc += w4 * subgroupBroadcast(v, 4u);
                                acc += w5 * subgroupBroadcast(v, 5u);
                                acc += w6 * subgroupBroadcast(v, 6u);
                                acc += w7 * subgroupBroadcast(v, 7u);
                                F[c] = FEAT_T(acc);
                            }
                        }
                    }
                }
                continue;
            }
            for (uint k = 0u; k < n && !done; k++) {
                vec4 co = s_conic_op[k];
                vec2 d = s_xy[k] - p;
                float sigma = 0.5 * (co.x * d.x * d.x + co.z * d.y * d.y) + co.y * d.x * d.y;
                if (sigma < 0.0) {
                    continue;
                }
                float alpha = min(ALPHA_MAX, co.w * exp(-sigma));
                if (alpha < ALPHA_MIN) {
                    continue;
                }
                float next_T = T * (1.0 - alpha);
                if (next_T < T_MIN) {
                    done = true;
                    break;
                }
                float w = alpha * T;
                if (walk == 0u) {
                    C += w * s_rgb[k];
                }
                uint fb = s_id[k] * D + c0;
                for (uint c = 0u; c < FEAT_CHUNK; c++) {
                    if (c0 + c < D) {
                        F[c] += FEAT_T(w) * features.v[fb + c];
                    }
                }
                T = next_T;
                last = start + k + 1u;
            }
        }
        if (inside) {
            if (walk == 0u) {
                vec3 outc = C + T * pc.background.rgb;
                out_rgb.v[3u * pidx] = outc.x;
                out_rgb.v[3u * pidx + 1u] = outc.y;
                out_rgb.v[3u * pidx + 2u] = outc.z;
                out_t.v[pidx] = T;
                out_last.v[pidx] = last;
            }
            for (uint c = 0u; c < FEAT_CHUNK; c++) {
                if (c0 + c < D) {
                    out_features.v[pidx * D + c0 + c] = F[c];
                }
            }
        }
    }
}
