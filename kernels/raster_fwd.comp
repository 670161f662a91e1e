#version 450
// Forward rasterization: one workgroup per 16×16 tile, one invocation per pixel
// (a run of PIX pixels on the broadcast walk, below).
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
// accumulator. There each invocation also blends PIX pixels (a vertical run of its tile
// column; the workgroup is 16 × 16/PIX), so that every read loop, broadcast and vote
// serves PIX pixels.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"
#include "gaussian.glsl"
#include "features.glsl"
// @variant f16: FEAT_F16=1

layout(local_size_x = 16, local_size_y_id = 2) in; // 16 rows; 16 / PIX with the broadcast walk

const uint BATCH = 256u;
layout(constant_id = 0) const uint FEAT_CHUNK = 16u; // channels per walk, set per device
// 1: blend through subgroup broadcasts (only set where subgroups have exactly SUB lanes)
layout(constant_id = 1) const uint SUB_BCAST = 0u;
// Pixels per invocation (broadcast walk only; the host sets local_size_y = 16 / PIX)
layout(constant_id = 3) const uint PIX = 1u;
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

// Stages list entries [start, min(start + BATCH, end)) in shared memory, `stride`
// invocations taking every stride-th slot.
void stage(uint start, uint end, uint lid, uint stride) {
    for (uint slot = lid; slot < BATCH; slot += stride) {
        uint j = start + slot;
        if (j < end) {
            uint g = values.v[j];
            s_id[slot] = g;
            s_xy[slot] = vec2(xy.v[2u * g], xy.v[2u * g + 1u]);
            s_conic_op[slot] = vec4(conic.v[3u * g], conic.v[3u * g + 1u], conic.v[3u * g + 2u], opacity.v[g]);
            s_rgb[slot] = vec3(rgb.v[3u * g], rgb.v[3u * g + 1u], rgb.v[3u * g + 2u]);
        }
    }
}

// One step of the broadcast walk: Gaussian k0 + K, held by lane K, blended into this
// invocation's PIX pixels; its weight for pixel r goes to w[r * SUB + K] (0 where it does
// not contribute or lies past the batch).
#define BLEND_STEP(K)                                                                    \
    {                                                                                    \
        vec2 g_xy = subgroupBroadcast(m_xy, K);                                          \
        vec4 co = subgroupBroadcast(m_co, K);                                            \
        vec3 g_rgb = subgroupBroadcast(m_rgb, K);                                        \
        [[unroll]] for (uint r = 0u; r < PIX; r++) {                                     \
            float W = 0.0;                                                               \
            if (!done[r] && k0 + K < n) {                                                \
                vec2 d = g_xy - p[r];                                                    \
                float sigma = 0.5 * (co.x * d.x * d.x + co.z * d.y * d.y) + co.y * d.x * d.y; \
                float alpha = min(ALPHA_MAX, co.w * exp(-sigma));                        \
                if (sigma >= 0.0 && alpha >= ALPHA_MIN) {                                \
                    float next_T = T[r] * (1.0 - alpha);                                 \
                    if (next_T < T_MIN) {                                                \
                        done[r] = true;                                                  \
                    } else {                                                             \
                        W = alpha * T[r];                                                \
                        T[r] = next_T;                                                   \
                        last[r] = start + k0 + K + 1u;                                   \
                    }                                                                    \
                }                                                                        \
            }                                                                            \
            if (walk == 0u) {                                                            \
                C[r] += W * g_rgb;                                                       \
            }                                                                            \
            w[r * SUB + K] = W;                                                          \
            wmax = max(wmax, W);                                                         \
        }                                                                                \
    }

// The broadcast walk (CPU devices with 8-lane subgroups): PIX pixels per invocation.
void broadcast_walk() {
    uvec2 tile = gl_WorkGroupID.xy;
    uint lid = gl_LocalInvocationIndex;
    const uint NINV = TILE * TILE / PIX;
    uvec2 range = ranges.v[tile.y * pc.tiles_x + tile.x];
    uint D = pc.channels;
    uint walks = max(1u, ceil_div(D, FEAT_CHUNK));
    uint sl = gl_SubgroupInvocationID; // < SUB: the host sets SUB_BCAST only then
    bool inside[PIX];
    vec2 p[PIX];
    uint pidx[PIX];
    [[unroll]] for (uint r = 0u; r < PIX; r++) {
        uvec2 pix = tile * TILE + uvec2(gl_LocalInvocationID.x, gl_LocalInvocationID.y * PIX + r);
        inside[r] = pix.x < pc.width && pix.y < pc.height;
        p[r] = vec2(pix) + 0.5;
        pidx[r] = pix.y * pc.width + pix.x;
    }

    for (uint walk = 0u; walk < walks; walk++) {
        uint c0 = walk * FEAT_CHUNK;
        float T[PIX];
        vec3 C[PIX];
        uint last[PIX];
        bool done[PIX];
        FEAT_T F[PIX * FEAT_CHUNK];
        [[unroll]] for (uint r = 0u; r < PIX; r++) {
            T[r] = 1.0;
            C[r] = vec3(0.0);
            last[r] = range.x;
            done[r] = !inside[r];
        }
        for (uint c = 0u; c < PIX * FEAT_CHUNK; c++) {
            F[c] = FEAT_T(0.0);
        }
        for (uint start = range.x; start < range.y; start += BATCH) {
            barrier();
            if (lid == 0u) {
                s_done = 0u;
            }
            barrier();
            bool all_done = true;
            [[unroll]] for (uint r = 0u; r < PIX; r++) {
                all_done = all_done && done[r];
            }
            if (all_done) {
                atomicAdd(s_done, 1u);
            }
            stage(start, range.y, lid, NINV);
            barrier();
            if (s_done == NINV) {
                break;
            }
            uint n = min(BATCH, range.y - start);
            // Lane l of each subgroup reads Gaussian k0 + l once; every pixel gets it by
            // broadcast with a constant lane: one read loop over the lanes per 8 Gaussians
            // instead of one per Gaussian.
            for (uint k0 = 0u; k0 < n; k0 += SUB) {
                all_done = true;
                [[unroll]] for (uint r = 0u; r < PIX; r++) {
                    all_done = all_done && done[r];
                }
                if (subgroupAll(all_done)) {
                    break;
                }
                uint kk = min(k0 + sl, n - 1u);
                vec2 m_xy = s_xy[kk];
                vec4 m_co = s_conic_op[kk];
                vec3 m_rgb = s_rgb[kk];
                uint m_id = s_id[kk];
                float w[PIX * SUB];
                float wmax = 0.0;
                BLEND_STEP(0)
                BLEND_STEP(1)
                BLEND_STEP(2)
                BLEND_STEP(3)
                BLEND_STEP(4)
                BLEND_STEP(5)
                BLEND_STEP(6)
                BLEND_STEP(7)
                if (subgroupAny(wmax > 0.0)) {
                    uint fb = m_id * D + c0;
                    for (uint c = 0u; c < FEAT_CHUNK; c++) {
                        if (c0 + c < D) {
                            float v = float(features.v[fb + c]);
                            float v0 = subgroupBroadcast(v, 0u), v1 = subgroupBroadcast(v, 1u);
                            float v2 = subgroupBroadcast(v, 2u), v3 = subgroupBroadcast(v, 3u);
                            float v4 = subgroupBroadcast(v, 4u), v5 = subgroupBroadcast(v, 5u);
                            float v6 = subgroupBroadcast(v, 6u), v7 = subgroupBroadcast(v, 7u);
                            [[unroll]] for (uint r = 0u; r < PIX; r++) {
                                // Eight terms summed in f32, then rounded once to the accumulator's type.
                                uint b = r * SUB;
                                float acc = float(F[r * FEAT_CHUNK + c]);
                                acc += w[b] * v0 + w[b + 1u] * v1 + w[b + 2u] * v2 + w[b + 3u] * v3;
                                acc += w[b + 4u] * v4 + w[b + 5u] * v5 + w[b + 6u] * v6 + w[b + 7u] * v7;
                                F[r * FEAT_CHUNK + c] = FEAT_T(acc);
                            }
                        }
                    }
                }
            }
        }
        [[unroll]] for (uint r = 0u; r < PIX; r++) {
            if (inside[r]) {
                uint pi = pidx[r];
                if (walk == 0u) {
                    vec3 outc = C[r] + T[r] * pc.background.rgb;
                    out_rgb.v[3u * pi] = outc.x;
                    out_rgb.v[3u * pi + 1u] = outc.y;
                    out_rgb.v[3u * pi + 2u] = outc.z;
                    out_t.v[pi] = T[r];
                    out_last.v[pi] = last[r];
                }
                for (uint c = 0u; c < FEAT_CHUNK; c++) {
                    if (c0 + c < D) {
                        out_features.v[pi * D + c0 + c] = F[r * FEAT_CHUNK + c];
                    }
                }
            }
        }
    }
}

// The shared-memory walk (GPUs): one pixel per invocation, every pixel reads Gaussian k
// from shared memory.
void shared_walk() {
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
            stage(start, range.y, lid, BATCH);
            barrier();
            if (s_done == BATCH) {
                break;
            }
            uint n = min(BATCH, range.y - start);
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

void main() {
    if (SUB_BCAST != 0u) {
        broadcast_walk();
    } else {
        shared_walk();
    }
}
