#version 450
// Backward rasterization: one workgroup per 16×16 tile, one invocation per pixel
// (a run of PIX pixels on the broadcast walk, below).
// The tile's list is walked back to front in batches of 256 (staged in shared memory as in
// raster_fwd). Each pixel starts from its final transmittance and its last contributor,
// and for each Gaussian it had blended recovers Tᵢ = T / (1 − αᵢ) and forms
// ∂L/∂αᵢ = Σ_ch (cᵢ Tᵢ − S_ch / (1 − αᵢ)) ∂L/∂C_ch + (fᵢ·∂L/∂F) Tᵢ − q / (1 − αᵢ),
// where S is the colour blended behind Gaussian i (plus T_final · background) and q the
// same for features, kept as the single scalar Σ_c S_feat,c ∂L/∂F_c: no per-pixel array of
// D accumulators. Gradients of the 2D mean, conic, opacity, colour and |∂L/∂mean2D| are
// summed over the subgroup (subgroupAdd), then over the workgroup in shared memory
// (11 floats per staged Gaussian, 11 KiB), and added to global memory once per Gaussian and
// workgroup after each batch; the D feature gradients go from the subgroup sum straight to
// global memory. Adds are f32 atomics where the device has them, compare-and-swap loops
// otherwise (variant `cas`). Subgroups with no contributing pixel skip the reductions.
// The walk starts at the tile's largest end of contributing list (the forward pass's
// `out_last`, maximised over the workgroup): what lies behind every pixel's last
// contributor, where the forward pass stopped, is never visited. On CPU devices
// (DF_CACHE ≥ D, set above 16 channels) each invocation first copies its pixel's D feature gradients into a
// private array: stack memory there, so the two reads per channel and contributor become
// contiguous loads instead of strided gathers; GPUs (DF_CACHE = 1) read them from global
// memory, where 128 private floats would spill.
// Broadcast walk (SUB_BCAST = 1; CPU devices with 8-lane subgroups): on llvmpipe a read
// of shared or global memory at an address the compiler cannot prove uniform, every
// atomic and every subgroup sum is a loop over the 8 lanes. So each subgroup takes the
// batch 8 Gaussians at a time: lane l reads Gaussian l's data once, every pixel gets it by
// subgroupBroadcast; the 8 feature dots fᵢ·∂L/∂F come first (one read of each feature per
// lane); then the 8 Gaussians back to front. Each invocation takes PIX pixels (a vertical
// run of its tile column; the workgroup is 16 × 16/PIX, the pixel loops unrolled so their
// state stays in registers) and sums their gradients in registers. The 8 Gaussians' sums
// then go over the subgroup by a butterfly of 7 shuffles that leaves Gaussian l's total in
// lane l (in place of 8 subgroup sums, 6-8% faster there), and the 8 lanes add them to
// shared and global memory together: one atomic loop for 8 Gaussians instead of 8.
// (Sums formed from 8 broadcasts instead of subgroupAdd were 3× slower; one ∂L/∂F read per
// channel for both the dots and the feature gradients, after a separate weights pass, was
// 1.5× slower at D = 122; a variant that wrote the blend weights of 16 Gaussians to shared
// memory and formed the feature gradients as a W·∂L/∂F product was 1.6× slower at
// D = 122.)
// ∂L/∂F rows are padded to an even stride DS (`feature_grad_stride`). Variants
// `*_pairs` (CPU devices with shaderInt64) read them two channels at a time as one
// uint64_t: llvmpipe loops over the lanes once per 32- or 64-bit load, so the broadcast
// walk's two ∂L/∂F reads per channel and pixel cost half as many loops.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_shuffle : require
#include "common.glsl"
#include "gaussian.glsl"
#include "features.glsl"
// @variant cas: ATOMIC_CAS=1
// @variant f16: FEAT_F16=1
// @variant cas_f16: ATOMIC_CAS=1 FEAT_F16=1
// @variant pairs: DF_PAIR=1
// @variant cas_pairs: ATOMIC_CAS=1 DF_PAIR=1
// @variant f16_pairs: FEAT_F16=1 DF_PAIR=1
// @variant cas_f16_pairs: ATOMIC_CAS=1 FEAT_F16=1 DF_PAIR=1
#ifdef DF_PAIR
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#endif

#include "atomics.glsl"
#ifndef ATOMIC_CAS
#define SHARED_T float
#define SHARED_ADD(i, val) atomicAdd(s_grad[i], (val))
#define SHARED_GET(i) s_grad[i]
#else
#define SHARED_T uint
#define SHARED_GET(i) uintBitsToFloat(s_grad[i])
#define SHARED_ADD(i, val)                                                               \
    {                                                                                    \
        uint sold_ = s_grad[i];                                                          \
        for (;;) {                                                                       \
            uint sprev_ = atomicCompSwap(s_grad[i], sold_, floatBitsToUint(uintBitsToFloat(sold_) + (val))); \
            if (sprev_ == sold_) break;                                                  \
            sold_ = sprev_;                                                              \
        }                                                                                \
    }
#endif

layout(local_size_x = 16, local_size_y_id = 2) in; // 16 rows; 16 / PIX with the broadcast walk

const uint BATCH = 256u;
layout(constant_id = 0) const uint DF_CACHE = 1u; // ≥ D: ∂L/∂F cached per pixel, set per device
// 1: Gaussians handed to the pixels by subgroup broadcast, sums handed back to one lane per
// Gaussian (only set where subgroups have exactly SUB lanes; see raster_fwd)
layout(constant_id = 1) const uint SUB_BCAST = 0u;
// Pixels per invocation (broadcast walk only; the host sets local_size_y = 16 / PIX)
layout(constant_id = 3) const uint PIX = 1u;
const uint SUB = 8u;

layout(push_constant) uniform Push {
    vec4 background;
    uint width;
    uint height;
    uint tiles_x;
    uint channels;
} pc;

layout(set = 0, binding = 0) readonly buffer Ranges { uvec2 v[]; } ranges;        // [tiles]
layout(set = 0, binding = 1) readonly buffer Values { uint v[]; } values;         // [isects]
layout(set = 0, binding = 2) readonly buffer Xy { float v[]; } xy;                // [N][2]
layout(set = 0, binding = 3) readonly buffer Conic { float v[]; } conic;          // [N][3]
layout(set = 0, binding = 4) readonly buffer Opacity { float v[]; } opacity;      // [N]
layout(set = 0, binding = 5) readonly buffer Rgb { float v[]; } rgb;              // [N][3]
layout(set = 0, binding = 6) readonly buffer Features { FEAT_T v[]; } features;   // [N][D]
layout(set = 0, binding = 7) readonly buffer OutT { float v[]; } out_t;           // [H][W]
layout(set = 0, binding = 8) readonly buffer OutLast { uint v[]; } out_last;      // [H][W]
layout(set = 0, binding = 9) readonly buffer DRgb { float v[]; } d_rgb;           // [H][W][3]
#ifdef DF_PAIR
layout(set = 0, binding = 10) readonly buffer DFeatures { uint64_t v[]; } d_features; // [H][W][DS / 2]
#else
layout(set = 0, binding = 10) readonly buffer DFeatures { float v[]; } d_features; // [H][W][DS]
#endif
layout(set = 0, binding = 11) buffer GXy { GRAD_T v[]; } g_xy;                    // [N][2]
layout(set = 0, binding = 12) buffer GConic { GRAD_T v[]; } g_conic;              // [N][3]
layout(set = 0, binding = 13) buffer GOpacity { GRAD_T v[]; } g_opacity;          // [N]
layout(set = 0, binding = 14) buffer GRgb { GRAD_T v[]; } g_rgb;                  // [N][3]
layout(set = 0, binding = 15) buffer GXyAbs { GRAD_T v[]; } g_xy_abs;             // [N][2]
layout(set = 0, binding = 16) buffer GFeatures { GRAD_T v[]; } g_features;        // [N][D]

shared uint s_id[BATCH];
shared vec2 s_xy[BATCH];
shared vec4 s_conic_op[BATCH];
shared vec3 s_rgb[BATCH];
// Per-batch geometry gradients (mean2D 2, |mean2D| 2, conic 3, opacity 1, colour 3), summed
// over the workgroup's subgroups before one global add per Gaussian and workgroup.
const uint NGEO = 11u;
shared SHARED_T s_grad[BATCH * NGEO];
shared uint s_end;

// Pixel r's ∂L/∂F, cached on CPU devices above 16 channels (DF_CACHE ≥ D).
float df_cache[DF_CACHE * PIX];

// ∂L/∂F entry j (pixel · DS + channel), and the pair of entries j, j + 1 for an even j.
#ifdef DF_PAIR
vec2 df_pair_at(uint j) {
    return uintBitsToFloat(unpack32(d_features.v[j >> 1u]));
}
float df_at(uint j) {
    return df_pair_at(j & ~1u)[j & 1u];
}
#else
float df_at(uint j) {
    return d_features.v[j];
}
vec2 df_pair_at(uint j) {
    return vec2(d_features.v[j], d_features.v[j + 1u]);
}
#endif

// The pair at j with the padding channel (two = false) read as 0, whatever it holds.
vec2 df_pair_masked(uint j, bool two) {
    vec2 v = df_pair_at(j);
    return vec2(v.x, two ? v.y : 0.0);
}

// ∂L/∂F of this invocation's pixel r, channels c and c + 1 (c even; the second is padding
// where c + 1 = D): cached or from global memory (0 outside the image).
#define DF2(r, c) (D <= DF_CACHE ? vec2(df_cache[(r) * DF_CACHE + (c)], (c) + 1u < D ? df_cache[(r) * DF_CACHE + (c) + 1u] : 0.0) : (inside[r] ? df_pair_masked(pidx[r] * DS + (c), (c) + 1u < D) : vec2(0.0)))

// Stages list entries [lo, hi) in shared memory and zeroes their gradient sums, `stride`
// invocations taking every stride-th slot.
void stage(uint lo, uint hi, uint lid, uint stride) {
    for (uint slot = lid; slot < BATCH; slot += stride) {
        uint j = lo + slot;
        if (j < hi) {
            uint g = values.v[j];
            s_id[slot] = g;
            s_xy[slot] = vec2(xy.v[2u * g], xy.v[2u * g + 1u]);
            s_conic_op[slot] = vec4(conic.v[3u * g], conic.v[3u * g + 1u], conic.v[3u * g + 2u], opacity.v[g]);
            s_rgb[slot] = vec3(rgb.v[3u * g], rgb.v[3u * g + 1u], rgb.v[3u * g + 2u]);
        }
        for (uint c = 0u; c < NGEO; c++) {
#ifdef ATOMIC_CAS
            s_grad[slot * NGEO + c] = 0u;
#else
            s_grad[slot * NGEO + c] = 0.0;
#endif
        }
    }
}

// Adds the batch's workgroup sums (slots [0, n)) to global memory, `stride` invocations
// taking every stride-th slot.
void flush(uint n, uint lid, uint stride) {
    for (uint slot = lid; slot < n; slot += stride) {
        uint g = s_id[slot];
        uint b0 = slot * NGEO;
        float v[NGEO];
        for (uint c = 0u; c < NGEO; c++) {
            v[c] = SHARED_GET(b0 + c);
        }
        if (v[0] != 0.0 || v[1] != 0.0) {
            ATOMIC_ADD(g_xy, 2u * g, v[0]);
            ATOMIC_ADD(g_xy, 2u * g + 1u, v[1]);
            ATOMIC_ADD(g_xy_abs, 2u * g, v[2]);
            ATOMIC_ADD(g_xy_abs, 2u * g + 1u, v[3]);
        }
        if (v[4] != 0.0 || v[5] != 0.0 || v[6] != 0.0) {
            ATOMIC_ADD(g_conic, 3u * g, v[4]);
            ATOMIC_ADD(g_conic, 3u * g + 1u, v[5]);
            ATOMIC_ADD(g_conic, 3u * g + 2u, v[6]);
        }
        if (v[7] != 0.0) {
            ATOMIC_ADD(g_opacity, g, v[7]);
        }
        if (v[8] != 0.0 || v[9] != 0.0 || v[10] != 0.0) {
            ATOMIC_ADD(g_rgb, 3u * g, v[8]);
            ATOMIC_ADD(g_rgb, 3u * g + 1u, v[9]);
            ATOMIC_ADD(g_rgb, 3u * g + 2u, v[10]);
        }
    }
}

// Broadcast walk, pass 1: which of this invocation's pixels blend Gaussian top - 1 - K of
// the batch (bit K of cmask[r]).
#define CONTRIB_STEP(K)                                                                  \
    if (K < top) {                                                                       \
        vec2 g_xy = subgroupBroadcast(m_xy, K);                                          \
        vec4 co = subgroupBroadcast(m_co, K);                                            \
        [[unroll]] for (uint r = 0u; r < PIX; r++) {                                     \
            vec2 d = g_xy - p[r];                                                        \
            float sigma = 0.5 * (co.x * d.x * d.x + co.z * d.y * d.y) + co.y * d.x * d.y; \
            float alpha = min(ALPHA_MAX, co.w * exp(-sigma));                            \
            if (inside[r] && lo + top - 1u - K < last[r] && sigma >= 0.0 && alpha >= ALPHA_MIN) { \
                cmask[r] |= 1u << K;                                                     \
            }                                                                            \
        }                                                                                \
    }

// Pass 3, back to front: Gaussian top - 1 - K's geometry gradients, summed over this
// invocation's pixels into slot K of gg[] (NGEO values per Gaussian: mean2D, |mean2D|,
// conic, opacity, colour, in the order of s_grad) for the butterfly sums that follow; pixel
// r's blend weight to w[r * SUB + K] for pass 4.
#define GRAD_STEP(K)                                                                     \
    [[unroll]] for (uint r = 0u; r < PIX; r++) {                                         \
        w[r * SUB + K] = 0.0;                                                            \
    }                                                                                    \
    if (subgroupAny((cm_all & (1u << K)) != 0u)) {                                       \
        vec2 g_xy = subgroupBroadcast(m_xy, K);                                          \
        vec4 co = subgroupBroadcast(m_co, K);                                            \
        vec3 col = subgroupBroadcast(m_rgb, K);                                          \
        vec2 gxy = vec2(0.0), gabs = vec2(0.0);                                          \
        vec3 gc = vec3(0.0), grgb = vec3(0.0);                                           \
        float go = 0.0;                                                                  \
        [[unroll]] for (uint r = 0u; r < PIX; r++) {                                     \
            if ((cmask[r] & (1u << K)) != 0u) {                                          \
                vec2 d = g_xy - p[r];                                                    \
                float sigma = 0.5 * (co.x * d.x * d.x + co.z * d.y * d.y) + co.y * d.x * d.y; \
                float G = exp(-sigma);                                                   \
                float raw = co.w * G;                                                    \
                float alpha = min(ALPHA_MAX, raw);                                       \
                float Ti = T[r] / (1.0 - alpha);                                         \
                float W = alpha * Ti;                                                    \
                w[r * SUB + K] = W;                                                      \
                float inv = 1.0 / (1.0 - alpha);                                         \
                float dot_f = e[r * SUB + K];                                            \
                float d_alpha = dot((col * Ti - S[r] * inv), dC[r]) + dot_f * Ti - q[r] * inv; \
                S[r] += col * W;                                                         \
                q[r] += W * dot_f;                                                       \
                T[r] = Ti;                                                               \
                bool live = raw <= ALPHA_MAX;                                            \
                float d_sigma = live ? -d_alpha * co.w * G : 0.0;                        \
                vec2 gp = vec2(co.x * d.x + co.y * d.y, co.z * d.y + co.y * d.x) * d_sigma; \
                gc += vec3(0.5 * d.x * d.x, d.x * d.y, 0.5 * d.y * d.y) * d_sigma;       \
                gxy += gp;                                                               \
                gabs += abs(gp);                                                         \
                go += live ? d_alpha * G : 0.0;                                          \
                grgb += W * dC[r];                                                       \
            }                                                                            \
        }                                                                                \
        gg[0u * SUB + K] = gxy.x;                                                        \
        gg[1u * SUB + K] = gxy.y;                                                        \
        gg[2u * SUB + K] = gabs.x;                                                       \
        gg[3u * SUB + K] = gabs.y;                                                       \
        gg[4u * SUB + K] = gc.x;                                                         \
        gg[5u * SUB + K] = gc.y;                                                         \
        gg[6u * SUB + K] = gc.z;                                                         \
        gg[7u * SUB + K] = go;                                                           \
        gg[8u * SUB + K] = grgb.x;                                                       \
        gg[9u * SUB + K] = grgb.y;                                                       \
        gg[10u * SUB + K] = grgb.z;                                                      \
    }

// Lane l gets the subgroup's sum of t_l: a butterfly of 7 shuffles (halving the values a
// lane holds at each step) in place of 8 subgroup sums.
#define LANE_SUMS(A, B) lane_sums(A[B], A[B + 1u], A[B + 2u], A[B + 3u], A[B + 4u], A[B + 5u], A[B + 6u], A[B + 7u])
float lane_sums(float t0, float t1, float t2, float t3, float t4, float t5, float t6, float t7) {
    uint l = gl_SubgroupInvocationID;
    bool b2 = (l & 4u) != 0u, b1 = (l & 2u) != 0u, b0 = (l & 1u) != 0u;
    float u0 = (b2 ? t4 : t0) + subgroupShuffleXor(b2 ? t0 : t4, 4u);
    float u1 = (b2 ? t5 : t1) + subgroupShuffleXor(b2 ? t1 : t5, 4u);
    float u2 = (b2 ? t6 : t2) + subgroupShuffleXor(b2 ? t2 : t6, 4u);
    float u3 = (b2 ? t7 : t3) + subgroupShuffleXor(b2 ? t3 : t7, 4u);
    float z0 = (b1 ? u2 : u0) + subgroupShuffleXor(b1 ? u0 : u2, 2u);
    float z1 = (b1 ? u3 : u1) + subgroupShuffleXor(b1 ? u1 : u3, 2u);
    return (b0 ? z1 : z0) + subgroupShuffleXor(b0 ? z0 : z1, 1u);
}

// A[k] = lane k's V for the 8 lanes (subgroupBroadcast needs a constant lane).
#define BCAST8(A, V)                                                                     \
    A[0] = subgroupBroadcast(V, 0u);                                                     \
    A[1] = subgroupBroadcast(V, 1u);                                                     \
    A[2] = subgroupBroadcast(V, 2u);                                                     \
    A[3] = subgroupBroadcast(V, 3u);                                                     \
    A[4] = subgroupBroadcast(V, 4u);                                                     \
    A[5] = subgroupBroadcast(V, 5u);                                                     \
    A[6] = subgroupBroadcast(V, 6u);                                                     \
    A[7] = subgroupBroadcast(V, 7u);

// The broadcast walk (CPU devices with 8-lane subgroups): PIX pixels per invocation.
void broadcast_walk() {
    uvec2 tile = gl_WorkGroupID.xy;
    uint lid = gl_LocalInvocationIndex;
    const uint NINV = TILE * TILE / PIX;
    uvec2 range = ranges.v[tile.y * pc.tiles_x + tile.x];
    uint D = pc.channels;
    uint DS = feature_grad_stride(D);
    uint sl = gl_SubgroupInvocationID; // < SUB: the host sets SUB_BCAST only then

    bool inside[PIX];
    vec2 p[PIX];
    uint pidx[PIX];
    float T[PIX];
    uint last[PIX];
    vec3 dC[PIX];
    vec3 S[PIX];
    float q[PIX];
    uint my_last = range.x;
    [[unroll]] for (uint r = 0u; r < PIX; r++) {
        uvec2 pix = tile * TILE + uvec2(gl_LocalInvocationID.x, gl_LocalInvocationID.y * PIX + r);
        inside[r] = pix.x < pc.width && pix.y < pc.height;
        p[r] = vec2(pix) + 0.5;
        uint pi = pix.y * pc.width + pix.x;
        pidx[r] = pi;
        T[r] = inside[r] ? out_t.v[pi] : 1.0;
        last[r] = inside[r] ? out_last.v[pi] : range.x;
        dC[r] = inside[r] ? vec3(d_rgb.v[3u * pi], d_rgb.v[3u * pi + 1u], d_rgb.v[3u * pi + 2u]) : vec3(0.0);
        S[r] = T[r] * pc.background.rgb;
        q[r] = 0.0;
        my_last = max(my_last, last[r]);
        if (D <= DF_CACHE) {
            for (uint c = 0u; c < D; c += 2u) {
                vec2 v = inside[r] ? df_pair_at(pi * DS + c) : vec2(0.0);
                df_cache[r * DF_CACHE + c] = v.x;
                if (c + 1u < D) {
                    df_cache[r * DF_CACHE + c + 1u] = v.y;
                }
            }
        }
    }

    if (lid == 0u) {
        s_end = range.x;
    }
    barrier();
    uint sg_last = subgroupMax(my_last);
    if (subgroupElect()) {
        atomicMax(s_end, sg_last);
    }
    barrier();
    uint end = s_end;
    uint count = end - range.x;
    for (uint done = 0u; done < count; done += BATCH) {
        uint hi = end - done;                   // batch covers [lo, hi)
        uint lo = hi - min(BATCH, count - done);
        barrier();
        stage(lo, hi, lid, NINV);
        barrier();
        for (uint top = hi - lo; top > 0u; top -= min(top, SUB)) {
            // Lane l holds Gaussian top - 1 - l (clamped into the batch).
            uint kl = top - 1u - min(sl, top - 1u);
            vec2 m_xy = s_xy[kl];
            vec4 m_co = s_conic_op[kl];
            vec3 m_rgb = s_rgb[kl];
            uint cmask[PIX];
            [[unroll]] for (uint r = 0u; r < PIX; r++) {
                cmask[r] = 0u;
            }
            CONTRIB_STEP(0u)
            CONTRIB_STEP(1u)
            CONTRIB_STEP(2u)
            CONTRIB_STEP(3u)
            CONTRIB_STEP(4u)
            CONTRIB_STEP(5u)
            CONTRIB_STEP(6u)
            CONTRIB_STEP(7u)
            uint cm_all = 0u;
            [[unroll]] for (uint r = 0u; r < PIX; r++) {
                cm_all |= cmask[r];
            }
            if (!subgroupAny(cm_all != 0u)) {
                continue;
            }
            // Lane l's Gaussian had a contributor in this subgroup.
            uint any_mask = subgroupOr(cm_all); // outside any branch: every lane's bits count
            bool mine_live = sl < top && ((any_mask >> sl) & 1u) != 0u;
            float w[PIX * SUB];
            // Pass 2: the 8 feature dots fᵢ·∂L/∂F of each pixel, for pass 3, two channels at
            // a time.
            uint m_id = s_id[kl];
            float e[PIX * SUB];
            [[unroll]] for (uint i = 0u; i < PIX * SUB; i++) {
                e[i] = 0.0;
            }
            for (uint c = 0u; c < D; c += 2u) {
                // Channels c and c + 1 (the second zero past the last channel).
                bool two = c + 1u < D;
                float v0 = float(features.v[m_id * D + c]);
                float v1 = two ? float(features.v[m_id * D + c + 1u]) : 0.0;
                float vk0[SUB], vk1[SUB];
                BCAST8(vk0, v0)
                BCAST8(vk1, v1)
                [[unroll]] for (uint r = 0u; r < PIX; r++) {
                    vec2 dfc = DF2(r, c);
                    [[unroll]] for (uint k = 0u; k < SUB; k++) {
                        e[r * SUB + k] += vk0[k] * dfc.x + vk1[k] * dfc.y;
                    }
                }
            }
            float gg[NGEO * SUB];
            [[unroll]] for (uint i = 0u; i < NGEO * SUB; i++) {
                gg[i] = 0.0;
            }
            GRAD_STEP(0u)
            GRAD_STEP(1u)
            GRAD_STEP(2u)
            GRAD_STEP(3u)
            GRAD_STEP(4u)
            GRAD_STEP(5u)
            GRAD_STEP(6u)
            GRAD_STEP(7u)
            // Lane l's sums for its Gaussian, added to the workgroup's in shared memory.
            float mg[NGEO];
            [[unroll]] for (uint i = 0u; i < NGEO; i++) {
                mg[i] = LANE_SUMS(gg, i * SUB);
            }
            if (mine_live) {
                uint b0 = kl * NGEO;
                [[unroll]] for (uint i = 0u; i < NGEO; i++) {
                    SHARED_ADD(b0 + i, mg[i]);
                }
            }
            // Pass 4: the 8 Gaussians' feature gradients Σ_px wᵢ ∂L/∂F, two channels at a time.
            for (uint c = 0u; c < D; c += 2u) {
                float t0[SUB], t1[SUB];
                [[unroll]] for (uint k = 0u; k < SUB; k++) {
                    t0[k] = 0.0;
                    t1[k] = 0.0;
                }
                [[unroll]] for (uint r = 0u; r < PIX; r++) {
                    vec2 dfc = DF2(r, c);
                    [[unroll]] for (uint k = 0u; k < SUB; k++) {
                        t0[k] += w[r * SUB + k] * dfc.x;
                        t1[k] += w[r * SUB + k] * dfc.y;
                    }
                }
                float mine0 = LANE_SUMS(t0, 0u);
                float mine1 = LANE_SUMS(t1, 0u);
                if (mine_live) {
                    ATOMIC_ADD(g_features, m_id * D + c, mine0);
                    if (c + 1u < D) {
                        ATOMIC_ADD(g_features, m_id * D + c + 1u, mine1);
                    }
                }
            }
        }
        barrier();
        flush(hi - lo, lid, NINV);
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
    uint DS = feature_grad_stride(D);

    float T = inside ? out_t.v[pidx] : 1.0;
    uint last = inside ? out_last.v[pidx] : range.x;
    vec3 dC = inside ? vec3(d_rgb.v[3u * pidx], d_rgb.v[3u * pidx + 1u], d_rgb.v[3u * pidx + 2u]) : vec3(0.0);
    vec3 S = T * pc.background.rgb;
    float q = 0.0;
    if (D <= DF_CACHE) {
        for (uint c = 0u; c < D; c++) {
            df_cache[c] = inside ? df_at(pidx * DS + c) : 0.0;
        }
    }

    if (lid == 0u) {
        s_end = range.x;
    }
    barrier();
    uint sg_last = subgroupMax(last);
    if (subgroupElect()) {
        atomicMax(s_end, sg_last);
    }
    barrier();
    uint end = s_end;
    uint count = end - range.x;
    for (uint done = 0u; done < count; done += BATCH) {
        uint hi = end - done;                   // batch covers [lo, hi)
        uint lo = hi - min(BATCH, count - done);
        barrier();
        stage(lo, hi, lid, BATCH);
        barrier();
        for (uint kk = hi - lo; kk > 0u; kk--) {
            uint k = kk - 1u;
            uint idx = lo + k;
            vec4 co = s_conic_op[k];
            vec2 d = s_xy[k] - p;
            float sigma = 0.5 * (co.x * d.x * d.x + co.z * d.y * d.y) + co.y * d.x * d.y;
            float G = exp(-sigma);
            float raw = co.w * G;
            float alpha = min(ALPHA_MAX, raw);
            bool contrib = inside && idx < last && sigma >= 0.0 && alpha >= ALPHA_MIN;
            if (!subgroupAny(contrib)) {
                continue;
            }
            uint g = s_id[k];
            float Ti = 0.0, w = 0.0, d_alpha = 0.0;
            if (contrib) {
                Ti = T / (1.0 - alpha);
                w = alpha * Ti;
                float dot_f = 0.0;
                if (D <= DF_CACHE) {
                    for (uint c = 0u; c < D; c++) {
                        dot_f += float(features.v[g * D + c]) * df_cache[c];
                    }
                } else {
                    for (uint c = 0u; c < D; c++) {
                        dot_f += float(features.v[g * D + c]) * df_at(pidx * DS + c);
                    }
                }
                vec3 col = s_rgb[k];
                float inv = 1.0 / (1.0 - alpha);
                d_alpha = dot((col * Ti - S * inv), dC) + dot_f * Ti - q * inv;
                S += col * w;
                q += w * dot_f;
                T = Ti;
            }
            bool live = contrib && raw <= ALPHA_MAX;
            float d_sigma = live ? -d_alpha * co.w * G : 0.0;
            vec3 gc = vec3(0.5 * d.x * d.x, d.x * d.y, 0.5 * d.y * d.y) * d_sigma;
            vec2 gxy = vec2(co.x * d.x + co.y * d.y, co.z * d.y + co.y * d.x) * d_sigma;
            float go = live ? d_alpha * G : 0.0;
            vec3 grgb = w * dC;

            vec2 sxy = subgroupAdd(gxy);
            vec2 sabs = subgroupAdd(abs(gxy));
            vec3 sconic = subgroupAdd(gc);
            float sop = subgroupAdd(go);
            vec3 srgb = subgroupAdd(grgb);
            if (subgroupElect()) {
                uint b0 = k * NGEO;
                SHARED_ADD(b0 + 0u, sxy.x);
                SHARED_ADD(b0 + 1u, sxy.y);
                SHARED_ADD(b0 + 2u, sabs.x);
                SHARED_ADD(b0 + 3u, sabs.y);
                SHARED_ADD(b0 + 4u, sconic.x);
                SHARED_ADD(b0 + 5u, sconic.y);
                SHARED_ADD(b0 + 6u, sconic.z);
                SHARED_ADD(b0 + 7u, sop);
                SHARED_ADD(b0 + 8u, srgb.x);
                SHARED_ADD(b0 + 9u, srgb.y);
                SHARED_ADD(b0 + 10u, srgb.z);
            }
            // w = 0 where the pixel did not blend Gaussian k, and the cache holds 0 outside
            // the image.
            if (D <= DF_CACHE) {
                for (uint c = 0u; c < D; c++) {
                    float gf = subgroupAdd(w * df_cache[c]);
                    if (subgroupElect()) {
                        ATOMIC_ADD(g_features, g * D + c, gf);
                    }
                }
            } else {
                for (uint c = 0u; c < D; c++) {
                    float gf = subgroupAdd(contrib ? w * df_at(pidx * DS + c) : 0.0);
                    if (subgroupElect()) {
                        ATOMIC_ADD(g_features, g * D + c, gf);
                    }
                }
            }
        }
        barrier();
        flush(hi - lo, lid, BATCH);
    }
}

void main() {
    if (SUB_BCAST != 0u) {
        broadcast_walk();
    } else {
        shared_walk();
    }
}
