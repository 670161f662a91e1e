#version 450
// Batched GEMM: C[b] = act(alpha · op(A[b]) · op(B[b]) + bias (+ C[b] when accumulating)),
// op = optional transpose, every matrix row-major with its own leading dimension, batch
// stride and element offset. One workgroup (16×16 invocations) computes a 64×64 tile of
// C for one batch entry (gl_WorkGroupID.z); each invocation accumulates a 4×4 block in f32
// registers. The K dimension is walked in steps of 16: the workgroup stages a 64×16 slab of
// op(A) and a 16×64 slab of op(B) in shared memory (2 × 16 × 65 floats = 8.3 KiB), each
// invocation loading 4 + 4 elements. With AB_F16 (A) / B_F16 (B) the operands are stored
// as f16 and widened on load; accumulation is always f32. Variant `gemv` (m = 1, a row
// vector times a matrix, as the background MLPs and their gradients): one invocation per
// output column walks k, 64 per workgroup, no shared memory, so no 63 of 64 tile rows idle.
// Variants `direct*` (the default on CPU devices): one workgroup is one 8-lane SIMD vector
// and computes a 16×32 tile, each invocation 16 rows × 4 columns (stride 8) in registers,
// with the operands read straight from the buffers (no staging, no barriers: on a CPU the
// caches stage, and llvmpipe's barriers cost more than they save). llvmpipe turns every
// load whose address differs across lanes into a loop over the lanes, so the kernel keeps
// those few: per k step each lane loads two rows' A element and four B elements, and the
// A values reach the other lanes by subgroupBroadcast (a register shuffle): 6 per-lane
// loads for 64 vector FMAs, against 8 for 16 in a 4×4 block per invocation. Measured 3-4×
// faster than that on llvmpipe (`sago-bench gemm`). Needs a subgroup of at least 8 lanes.
// Variants `direct_p2*` (f32 shapes with even k, leading dimensions and offsets): each
// per-lane load fetches two floats as one uint64_t, with 2 or 4 (`_r4`) rows per lane;
// one variant per transpose pair.
// Variant `direct_texels` (the default on CPU devices for f32 shapes aligned to 4 floats,
// `GemmShape::texels`): A and B are bound as uniform texel buffers of RGBA32F texels and
// read four floats per texelFetch. llvmpipe fetches a texel for all lanes at once with
// vector gathers, where a storage-buffer load is a loop over the lanes, so this kernel
// reads 4 floats per lane for the cost of one 64-bit per-lane load. Spec constants choose
// the transposes and the tile: TEX_R (1, 2 or 4) rows per lane, TEX_C (4 or 8) columns per
// lane, a (8·TEX_R) × (8·TEX_C) tile per workgroup; A's rows broadcast as in `direct`.
// Each lane owns 4 adjacent columns per 32. Variant `direct_texels_c4` (C and a column
// bias 4-aligned too) also writes C and reads the bias as RGBA32F texels: llvmpipe stores
// one texel per lane where a storage buffer stores each float lane by lane, which cost a
// quarter of a short-k product.
// Variants for one output row or column, where a 32 × 64 tile wastes all but one (CPU
// devices, f32, one 8-lane workgroup):
// `gemv_texels` (m = 1: column sums and vector-matrix products): one invocation walks k
// for GEMV_QUADS texels of 4 adjacent output columns, A's element the same for every lane
// and B's rows as texels; `rowdot_texels` (n = 1: matrix-vector products): one
// invocation per output row of ROWDOT_ROWS, A's row 4 k per texel, B's column the same
// for every lane. A k ≤ 4 variant of the same kind (B's values loaded once, one row's A
// values per step) ran no faster than the tile one on outer products and slower on the
// positional projection, so k = 1 products keep the tile kernel.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_ballot : require
#include "common.glsl"
#include "nn.glsl"
// @variant f16: A_F16=1 B_F16=1
// @variant wf16: B_F16=1
// @variant gemv: GEMV=1
// @variant direct: DIRECT=1
// @variant direct_f16: DIRECT=1 A_F16=1 B_F16=1
// @variant direct_wf16: DIRECT=1 B_F16=1
// @variant direct_p2: DIRECT=1 PAIR=1 A_PAIR_M=0 B_PAIR_K=0 P2_ROWS_PER_LANE=2
// @variant direct_p2_r4: DIRECT=1 PAIR=1 A_PAIR_M=0 B_PAIR_K=0 P2_ROWS_PER_LANE=4
// @variant direct_p2_ta: DIRECT=1 PAIR=1 A_PAIR_M=1 B_PAIR_K=0 P2_ROWS_PER_LANE=2
// @variant direct_p2_ta_r4: DIRECT=1 PAIR=1 A_PAIR_M=1 B_PAIR_K=0 P2_ROWS_PER_LANE=4
// @variant direct_p2_tb: DIRECT=1 PAIR=1 A_PAIR_M=0 B_PAIR_K=1 P2_ROWS_PER_LANE=2
// @variant direct_p2_tb_r4: DIRECT=1 PAIR=1 A_PAIR_M=0 B_PAIR_K=1 P2_ROWS_PER_LANE=4
// @variant direct_p2_ta_tb: DIRECT=1 PAIR=1 A_PAIR_M=1 B_PAIR_K=1 P2_ROWS_PER_LANE=2
// @variant direct_p2_ta_tb_r4: DIRECT=1 PAIR=1 A_PAIR_M=1 B_PAIR_K=1 P2_ROWS_PER_LANE=4
// @variant direct_texels: DIRECT=1 TEX=1
// @variant direct_texels_c4: DIRECT=1 TEX=1 TEX_C4=1
// @variant gemv_texels: TEXV=1 GEMV_TEX=1 TEX=1 A_BUF=1
// @variant rowdot_texels: TEXV=1 ROWDOT=1 TEX=1 B_BUF=1

#if defined(TEX) || defined(TEX_C4)
// texelFetch on a textureBuffer: no sampler, so no OpTypeSampledImage of a buffer, which
// SPIR-V 1.6 deprecates.
#extension GL_EXT_samplerless_texture_functions : require
#endif
#if defined(A_F16) || defined(B_F16)
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#endif
#ifdef PAIR
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#define A_T uint64_t
#define B_T uint64_t
#else
#ifdef A_F16
#define A_T float16_t
#else
#define A_T float
#endif
#ifdef B_F16
#define B_T float16_t
#else
#define B_T float
#endif
#endif

#ifdef TEXV
layout(local_size_x = 8) in; // one SIMD vector of a 256-bit CPU device
// Work per workgroup (the host's tiles): llvmpipe pays a fixed cost per workgroup, which
// an 8-lane one of a single texel per lane did not cover (slower than the tile kernel,
// per label in `sago-bench gold-train --labels`). `gemv_texels`: GEMV_QUADS texels of columns per lane (256 columns);
// `rowdot_texels`: ROWDOT_ROWS rows per lane (64 rows).
const uint GEMV_QUADS = 8u;
const uint ROWDOT_ROWS = 8u;
#elif defined(GEMV)
layout(local_size_x = 64) in;
#elif defined(DIRECT)
// One SIMD vector of a 256-bit CPU device per workgroup; the tile is DIRECT_ROWS rows ×
// DIRECT_LANES · DIRECT_COLS columns (the host's `DIRECT_TILE_M` / `DIRECT_TILE_N`).
const uint DIRECT_LANES = 8u;
#ifdef TEX
layout(constant_id = 0) const uint TEX_TA = 0u; // op(A) = Aᵀ
layout(constant_id = 1) const uint TEX_TB = 0u; // op(B) = Bᵀ
layout(constant_id = 2) const uint TEX_R = 4u;  // rows per lane: 1, 2 or 4 (4 with TEX_TA)
layout(constant_id = 3) const uint TEX_C = 8u;  // columns per lane: 4 or 8
const uint DIRECT_ROWS = TEX_R * DIRECT_LANES;
#elif defined(PAIR)
const uint P2_RPL = P2_ROWS_PER_LANE;
const uint DIRECT_ROWS = P2_RPL * DIRECT_LANES;
#else
const uint DIRECT_ROWS = 2u * DIRECT_LANES; // two A loads per lane and k step
#endif
#ifndef TEX
const uint DIRECT_COLS = 4u;
#endif
layout(local_size_x = 8) in;
#else
layout(local_size_x = 16, local_size_y = 16) in;
#endif

const uint TILE = 64u;
const uint KT = 16u;
const uint FLAG_TRANS_A = 1u;
const uint FLAG_TRANS_B = 2u;
const uint FLAG_BIAS_COL = 4u;   // bias[n] added to every row
const uint FLAG_BIAS_ROW = 8u;   // bias[m] added to every column
const uint FLAG_ACCUMULATE = 16u;

layout(push_constant) uniform Push {
    uint m;
    uint n;
    uint k;
    uint lda;
    uint ldb;
    uint ldc;
    uint stride_a;  // batch strides, elements
    uint stride_b;
    uint stride_c;
    uint off_a;     // element offsets of batch 0
    uint off_b;
    uint off_c;
    uint off_bias;
    uint flags;
    uint act;       // ACT_* of nn.glsl
    float alpha;
} pc;

// The degenerate variants read the operand whose element is the same for every lane from
// a storage buffer (one load), the other as texels.
#if defined(TEX) && !defined(A_BUF)
layout(set = 0, binding = 0) uniform textureBuffer a;                // RGBA32F texels
#else
layout(set = 0, binding = 0) readonly buffer A { A_T v[]; } a;       // op(A): [batch][m][k]
#endif
#if defined(TEX) && !defined(B_BUF)
layout(set = 0, binding = 1) uniform textureBuffer b;
#else
layout(set = 0, binding = 1) readonly buffer B { B_T v[]; } b;       // op(B): [batch][k][n]
#endif
#ifdef TEX_C4
layout(set = 0, binding = 2) uniform textureBuffer bias;
layout(set = 0, binding = 3, rgba32f) uniform imageBuffer c;
#else
layout(set = 0, binding = 2) readonly buffer Bias { float v[]; } bias; // [n] or [m]
layout(set = 0, binding = 3) buffer C { float v[]; } c;              // [batch][m][n]
#endif

#if !defined(GEMV) && !defined(DIRECT) && !defined(TEXV)
shared float s_a[KT][TILE + 1u];
shared float s_b[KT][TILE + 1u];
#endif

#if !defined(DIRECT) && !defined(TEXV)
float load_a(uint base, uint row, uint kk) {
    if (row >= pc.m || kk >= pc.k) {
        return 0.0;
    }
    uint i = (pc.flags & FLAG_TRANS_A) != 0u ? kk * pc.lda + row : row * pc.lda + kk;
    return float(a.v[base + i]);
}

float load_b(uint base, uint kk, uint col) {
    if (col >= pc.n || kk >= pc.k) {
        return 0.0;
    }
    uint i = (pc.flags & FLAG_TRANS_B) != 0u ? col * pc.ldb + kk : kk * pc.ldb + col;
    return float(b.v[base + i]);
}
#endif

#ifndef TEX_C4
float epilogue(float acc, uint row, uint col, uint ci) {
    float v = pc.alpha * acc;
    if ((pc.flags & FLAG_BIAS_COL) != 0u) {
        v += bias.v[pc.off_bias + col];
    }
    if ((pc.flags & FLAG_BIAS_ROW) != 0u) {
        v += bias.v[pc.off_bias + row];
    }
    if ((pc.flags & FLAG_ACCUMULATE) != 0u) {
        v += c.v[ci];
    }
    return nn_act(v, pc.act);
}
#endif

#ifdef TEXV
// Element i of A, B (a texel operand's from the texel holding it).
float a_at(uint i) {
#ifdef A_BUF
    return a.v[i];
#else
    return texelFetch(a, int(i / 4u))[i % 4u];
#endif
}

float b_at(uint i) {
#ifdef B_BUF
    return b.v[i];
#else
    return texelFetch(b, int(i / 4u))[i % 4u];
#endif
}
#endif

#ifdef GEMV_TEX
// m = 1. The host checks B untransposed with n, ldb, its offset and batch stride
// multiples of 4.
void main() {
    uint batch = gl_WorkGroupID.z;
    uint col0 = gl_WorkGroupID.x * (32u * GEMV_QUADS) + 4u * gl_LocalInvocationID.x;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    // A is [1][k], or [k][1] transposed.
    uint sa = (pc.flags & FLAG_TRANS_A) != 0u ? pc.lda : 1u;
    int ldb4 = int(pc.ldb / 4u);
    vec4 acc[GEMV_QUADS];
    for (uint q = 0u; q < GEMV_QUADS; q++) {
        acc[q] = vec4(0.0);
    }
    // The lane's texels: columns col0 + 32 q, 4 each (n % 4 == 0: in or out whole).
    uint quads = min(GEMV_QUADS, (pc.n + 31u - min(col0, pc.n + 31u)) / 32u);
    int tb = int((base_b + col0) / 4u);
    for (uint kk = 0u; kk < pc.k; kk++) {
        float av = a_at(base_a + kk * sa);
        int row = tb + int(kk) * ldb4;
        for (uint q = 0u; q < quads; q++) {
            acc[q] = fma(vec4(av), texelFetch(b, row + int(8u * q)), acc[q]);
        }
    }
    uint base_c = pc.off_c + batch * pc.stride_c;
    for (uint q = 0u; q < quads; q++) {
        uint col = col0 + 32u * q;
        for (uint j = 0u; j < 4u; j++) {
            uint ci = base_c + col + j;
            c.v[ci] = epilogue(acc[q][j], 0u, col + j, ci);
        }
    }
}
#elif defined(ROWDOT)
// n = 1. The host checks A untransposed with k, lda, its offset and batch stride
// multiples of 4.
void main() {
    uint batch = gl_WorkGroupID.z;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    // B's column: [k][1], or [1][k] transposed; the same for every lane.
    uint sb = (pc.flags & FLAG_TRANS_B) != 0u ? 1u : pc.ldb;
    uint base_c = pc.off_c + batch * pc.stride_c;
    for (uint r = 0u; r < ROWDOT_ROWS; r++) {
        uint row = (gl_WorkGroupID.y * ROWDOT_ROWS + r) * 8u + gl_LocalInvocationID.x;
        if (row >= pc.m) {
            break;
        }
        int ta = int((base_a + row * pc.lda) / 4u);
        float acc = 0.0;
        for (uint q = 0u; q < pc.k / 4u; q++) {
            uint kb = base_b + 4u * q * sb;
            vec4 bv = vec4(b_at(kb), b_at(kb + sb), b_at(kb + 2u * sb), b_at(kb + 3u * sb));
            acc += dot(texelFetch(a, ta + int(q)), bv);
        }
        uint ci = base_c + row * pc.ldc;
        c.v[ci] = epilogue(acc, row, 0u, ci);
    }
}
#elif defined(GEMV)
void main() {
    uint batch = gl_WorkGroupID.z;
    uint col = gl_WorkGroupID.x * 64u + gl_LocalInvocationID.x;
    if (col >= pc.n) {
        return;
    }
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    float acc = 0.0;
    for (uint kk = 0u; kk < pc.k; kk++) {
        acc = fma(load_a(base_a, 0u, kk), load_b(base_b, kk, col), acc);
    }
    uint ci = pc.off_c + batch * pc.stride_c + col;
    c.v[ci] = epilogue(acc, 0u, col, ci);
}
#elif defined(TEX)
// A step covers KQ values of k: 4 when an operand is read along k (A untransposed, or B
// transposed: one texel holds 4 k of one row or column; the host checks k % 4 == 0),
// otherwise 1 (each texel holds 4 adjacent rows of Aᵀ or 4 adjacent columns of B).
const uint KQ = (TEX_TA == 0u || TEX_TB == 1u) ? 4u : 1u;

// Output column of the lane's column slot j: its 4 adjacent columns of each 32 (one
// texel of an untransposed B or of C).
uint tex_col(uint col0, uint lane, uint j) {
    return col0 + 4u * DIRECT_LANES * (j / 4u) + 4u * lane + j % 4u;
}

void main() {
    uint batch = gl_WorkGroupID.z;
    uint row0 = gl_WorkGroupID.y * DIRECT_ROWS;
    uint col0 = gl_WorkGroupID.x * (DIRECT_LANES * TEX_C);
    uint lane = gl_LocalInvocationID.x;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    // Texel indices (float index / 4; the host checks every term is a multiple of 4).
    // Out-of-range rows and columns read a clamped in-range texel and are never stored.
    int ia[TEX_R];
    for (uint r = 0u; r < TEX_R; r++) {
        uint row = row0 + TEX_R * lane + r;
        ia[r] = TEX_TA == 1u ? int((base_a + min(row, pc.m - 4u)) / 4u)
                             : int((base_a + min(row, pc.m - 1u) * pc.lda) / 4u);
    }
    int ib[TEX_C];
    for (uint j = 0u; j < TEX_C; j++) {
        uint col = tex_col(col0, lane, j);
        ib[j] = TEX_TB == 1u ? int((base_b + min(col, pc.n - 1u) * pc.ldb) / 4u)
                             : int((base_b + min(col - col % 4u, pc.n - 4u)) / 4u);
    }
    int lda4 = int(pc.lda / 4u), ldb4 = int(pc.ldb / 4u);
    float acc[DIRECT_ROWS][TEX_C];
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        for (uint j = 0u; j < TEX_C; j++) {
            acc[i][j] = 0.0;
        }
    }
    uint steps = pc.k / KQ;
    for (uint q = 0u; q < steps; q++) {
        // ak[t][r]: the lane's row r at k = KQ·q + t; bk[t][j]: its column slot j.
        float ak[KQ][TEX_R], bk[KQ][TEX_C];
        if (TEX_TA == 1u) {
            for (uint t = 0u; t < KQ; t++) {
                vec4 v = texelFetch(a, ia[0] + int(KQ * q + t) * lda4);
                for (uint r = 0u; r < TEX_R; r++) {
                    ak[t][r] = v[r];
                }
            }
        } else {
            for (uint r = 0u; r < TEX_R; r++) {
                vec4 v = texelFetch(a, ia[r] + int(q));
                for (uint t = 0u; t < KQ; t++) {
                    ak[t][r] = v[t];
                }
            }
        }
        if (TEX_TB == 1u) {
            for (uint j = 0u; j < TEX_C; j++) {
                vec4 v = texelFetch(b, ib[j] + int(q));
                for (uint t = 0u; t < KQ; t++) {
                    bk[t][j] = v[t];
                }
            }
        } else {
            for (uint t = 0u; t < KQ; t++) {
                for (uint h = 0u; h < TEX_C / 4u; h++) {
                    vec4 v = texelFetch(b, ib[4u * h] + int(KQ * q + t) * ldb4);
                    for (uint c4 = 0u; c4 < 4u; c4++) {
                        bk[t][4u * h + c4] = v[c4];
                    }
                }
            }
        }
        for (uint t = 0u; t < KQ; t++) {
            // subgroupBroadcast needs a constant lane: one line per lane I.
#define TEX_ROW(I)                                                     \
            for (uint r = 0u; r < TEX_R; r++) {                        \
                float av = subgroupBroadcast(ak[t][r], I);             \
                for (uint j = 0u; j < TEX_C; j++) {                    \
                    acc[TEX_R * I + r][j] = fma(av, bk[t][j], acc[TEX_R * I + r][j]); \
                }                                                      \
            }
            TEX_ROW(0u) TEX_ROW(1u) TEX_ROW(2u) TEX_ROW(3u)
            TEX_ROW(4u) TEX_ROW(5u) TEX_ROW(6u) TEX_ROW(7u)
#undef TEX_ROW
        }
    }
    uint base_c = pc.off_c + batch * pc.stride_c;
#ifdef TEX_C4
    // Rows are uniform across the lanes, so a row bias is one texel's component.
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        uint row = row0 + i;
        if (row >= pc.m) {
            continue;
        }
        float row_bias = 0.0;
        if ((pc.flags & FLAG_BIAS_ROW) != 0u) {
            uint bi = pc.off_bias + row;
            row_bias = texelFetch(bias, int(bi / 4u))[bi % 4u];
        }
        for (uint h = 0u; h < TEX_C / 4u; h++) {
            uint col = tex_col(col0, lane, 4u * h);
            if (col >= pc.n) { // n % 4 == 0: the texel is in or out whole
                continue;
            }
            vec4 v = pc.alpha * vec4(acc[i][4u * h], acc[i][4u * h + 1u],
                                     acc[i][4u * h + 2u], acc[i][4u * h + 3u]) + row_bias;
            if ((pc.flags & FLAG_BIAS_COL) != 0u) {
                v += texelFetch(bias, int((pc.off_bias + col) / 4u));
            }
            int ci = int((base_c + row * pc.ldc + col) / 4u);
            if ((pc.flags & FLAG_ACCUMULATE) != 0u) {
                v += imageLoad(c, ci);
            }
            imageStore(c, ci, vec4(nn_act(v.x, pc.act), nn_act(v.y, pc.act),
                                   nn_act(v.z, pc.act), nn_act(v.w, pc.act)));
        }
    }
#else
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        uint row = row0 + i;
        if (row >= pc.m) {
            continue;
        }
        for (uint j = 0u; j < TEX_C; j++) {
            uint col = tex_col(col0, lane, j);
            if (col >= pc.n) {
                continue;
            }
            uint ci = base_c + row * pc.ldc + col;
            c.v[ci] = epilogue(acc[i][j], row, col, ci);
        }
    }
#endif
}
#elif defined(PAIR)
// The `direct` kernel reading its operands two floats per 64-bit load, for f32 shapes
// whose paired axes are even (the host checks k, the leading dimensions, strides and
// offsets, and m for A_PAIR_M, n for B_PAIR_K = 0). A llvmpipe per-lane load is a loop
// over the lanes and one runs per 32- or 64-bit component, so a vec4 costs four loops and
// a uint64_t one. Lane l owns P2_ROWS_PER_LANE (2 or 4; the host takes 4 above m = 16)
// adjacent rows of the tile, 16 or 32 rows. A_PAIR_M = 0: A's rows run along k, one load
// gives k and k + 1 of one row; A_PAIR_M = 1 (transposed A): one load gives two adjacent
// rows at one k. B_PAIR_K = 0: the lane's columns are 4l .. 4l + 3, two loads per k;
// B_PAIR_K = 1 (transposed B): columns l + 8j, one load gives k and k + 1. With 4 rows per
// lane that is 4 loads per k step for 128 FMAs, against 6 for 64 one float at a time.
vec2 pair(uint64_t v) {
    return uintBitsToFloat(unpackUint2x32(v));
}

void main() {
    uint batch = gl_WorkGroupID.z;
    uint row0 = gl_WorkGroupID.y * DIRECT_ROWS;
    uint col0 = gl_WorkGroupID.x * (DIRECT_LANES * DIRECT_COLS);
    uint lane = gl_LocalInvocationID.x;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    uint ra = row0 + P2_RPL * lane;
#if A_PAIR_M == 1
    // m is even, so clamped pair starts stay inside the k row.
    uint ia[P2_RPL / 2u];
    for (uint p = 0u; p < P2_RPL / 2u; p++) {
        ia[p] = (base_a + min(ra + 2u * p, pc.m - 2u)) / 2u;
    }
    uint lda2 = pc.lda / 2u;
#else
    uint ia[P2_RPL];
    for (uint r = 0u; r < P2_RPL; r++) {
        ia[r] = (base_a + min(ra + r, pc.m - 1u) * pc.lda) / 2u;
    }
#endif
    uint col[DIRECT_COLS];
#if B_PAIR_K == 1
    uint ib[DIRECT_COLS];
    for (uint j = 0u; j < DIRECT_COLS; j++) {
        col[j] = col0 + lane + DIRECT_LANES * j;
        ib[j] = (base_b + min(col[j], pc.n - 1u) * pc.ldb) / 2u;
    }
#else
    for (uint j = 0u; j < DIRECT_COLS; j++) {
        col[j] = col0 + DIRECT_COLS * lane + j;
    }
    // n is even, so clamped pair starts stay inside the row.
    uint ib0 = (base_b + min(col[0], pc.n - 2u)) / 2u;
    uint ib1 = (base_b + min(col[2], pc.n - 2u)) / 2u;
    uint ldb2 = pc.ldb / 2u;
#endif
    float acc[DIRECT_ROWS][DIRECT_COLS];
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        for (uint j = 0u; j < DIRECT_COLS; j++) {
            acc[i][j] = 0.0;
        }
    }
    uint k2 = pc.k / 2u;
    for (uint q = 0u; q < k2; q++) {
        // The lane's rows at k = 2q and 2q + 1.
        float mine[2][P2_RPL];
#if A_PAIR_M == 1
        for (uint t = 0u; t < 2u; t++) {
            for (uint p = 0u; p < P2_RPL / 2u; p++) {
                vec2 v = pair(a.v[ia[p] + (2u * q + t) * lda2]);
                mine[t][2u * p] = v.x;
                mine[t][2u * p + 1u] = v.y;
            }
        }
#else
        for (uint r = 0u; r < P2_RPL; r++) {
            vec2 v = pair(a.v[ia[r] + q]);
            mine[0][r] = v.x;
            mine[1][r] = v.y;
        }
#endif
#if B_PAIR_K == 1
        vec2 bq[DIRECT_COLS];
        for (uint j = 0u; j < DIRECT_COLS; j++) {
            bq[j] = pair(b.v[ib[j] + q]);
        }
#define P2_B(T) vec4 bv = vec4(bq[0][T], bq[1][T], bq[2][T], bq[3][T]);
#else
#define P2_B(T)                                                        \
        uint kb = (2u * q + T) * ldb2;                                 \
        vec4 bv = vec4(pair(b.v[ib0 + kb]), pair(b.v[ib1 + kb]));
#endif
        // subgroupBroadcast needs a constant lane: one line per lane I.
#define P2_ROW(T, I)                                                   \
        for (uint r = 0u; r < P2_RPL; r++) {                           \
            float av = subgroupBroadcast(mine[T][r], I);               \
            for (uint j = 0u; j < DIRECT_COLS; j++) {                  \
                acc[P2_RPL * I + r][j] = fma(av, bv[j], acc[P2_RPL * I + r][j]); \
            }                                                          \
        }
#define P2_STEP(T)                                                     \
        {                                                              \
            P2_B(T)                                                    \
            P2_ROW(T, 0u) P2_ROW(T, 1u) P2_ROW(T, 2u) P2_ROW(T, 3u)    \
            P2_ROW(T, 4u) P2_ROW(T, 5u) P2_ROW(T, 6u) P2_ROW(T, 7u)    \
        }
        P2_STEP(0u) P2_STEP(1u)
#undef P2_STEP
#undef P2_ROW
#undef P2_B
    }
    uint base_c = pc.off_c + batch * pc.stride_c;
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        uint row = row0 + i;
        if (row >= pc.m) {
            continue;
        }
        for (uint j = 0u; j < DIRECT_COLS; j++) {
            if (col[j] >= pc.n) {
                continue;
            }
            uint ci = base_c + row * pc.ldc + col[j];
            c.v[ci] = epilogue(acc[i][j], row, col[j], ci);
        }
    }
}
#elif defined(DIRECT)
void main() {
    uint batch = gl_WorkGroupID.z;
    uint row0 = gl_WorkGroupID.y * DIRECT_ROWS;
    uint col0 = gl_WorkGroupID.x * (DIRECT_LANES * DIRECT_COLS);
    uint lane = gl_LocalInvocationID.x;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    bool ta = (pc.flags & FLAG_TRANS_A) != 0u;
    bool tb = (pc.flags & FLAG_TRANS_B) != 0u;
    // Lane i loads row row0 + i of op(A) and the others read it through a subgroup
    // broadcast (a register shuffle), so each k step costs 1 + DIRECT_COLS per-lane loads
    // for DIRECT_ROWS · DIRECT_COLS FMAs. Out-of-range rows and columns read a clamped
    // in-range element and are never stored, so the k loop has no bounds tests.
    uint sa = ta ? pc.lda : 1u, sb = tb ? 1u : pc.ldb;
    uint r0 = min(row0 + lane, pc.m - 1u), r1 = min(row0 + DIRECT_LANES + lane, pc.m - 1u);
    uint ia0 = base_a + (ta ? r0 : r0 * pc.lda), ia1 = base_a + (ta ? r1 : r1 * pc.lda);
    uint ib[DIRECT_COLS];
    for (uint j = 0u; j < DIRECT_COLS; j++) {
        uint cc = min(col0 + lane + DIRECT_LANES * j, pc.n - 1u);
        ib[j] = base_b + (tb ? cc * pc.ldb : cc);
    }
    float acc[DIRECT_ROWS][DIRECT_COLS];
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        for (uint j = 0u; j < DIRECT_COLS; j++) {
            acc[i][j] = 0.0;
        }
    }
    for (uint kk = 0u; kk < pc.k; kk++) {
        float bv[DIRECT_COLS];
        for (uint j = 0u; j < DIRECT_COLS; j++) {
            bv[j] = float(b.v[ib[j] + kk * sb]);
        }
        float mine = float(a.v[ia0 + kk * sa]), mine1 = float(a.v[ia1 + kk * sa]);
        // subgroupBroadcast needs a constant lane: one line per row.
#define DIRECT_ROW(I)                                                  \
        {                                                              \
            float av = subgroupBroadcast(mine, I);                     \
            float av1 = subgroupBroadcast(mine1, I);                   \
            for (uint j = 0u; j < DIRECT_COLS; j++) {                  \
                acc[I][j] = fma(av, bv[j], acc[I][j]);                 \
                acc[I + DIRECT_LANES][j] = fma(av1, bv[j], acc[I + DIRECT_LANES][j]); \
            }                                                          \
        }
        DIRECT_ROW(0u) DIRECT_ROW(1u) DIRECT_ROW(2u) DIRECT_ROW(3u)
        DIRECT_ROW(4u) DIRECT_ROW(5u) DIRECT_ROW(6u) DIRECT_ROW(7u)
#undef DIRECT_ROW
    }
    uint base_c = pc.off_c + batch * pc.stride_c;
    for (uint i = 0u; i < DIRECT_ROWS; i++) {
        uint row = row0 + i;
        if (row >= pc.m) {
            continue;
        }
        for (uint j = 0u; j < DIRECT_COLS; j++) {
            uint col = col0 + lane + DIRECT_LANES * j;
            if (col >= pc.n) {
                continue;
            }
            uint ci = base_c + row * pc.ldc + col;
            c.v[ci] = epilogue(acc[i][j], row, col, ci);
        }
    }
}
#else
void main() {
    uint batch = gl_WorkGroupID.z;
    uint row0 = gl_WorkGroupID.y * TILE;
    uint col0 = gl_WorkGroupID.x * TILE;
    uint tx = gl_LocalInvocationID.x, ty = gl_LocalInvocationID.y;
    uint lid = ty * 16u + tx;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;

    float acc[4][4];
    for (uint i = 0u; i < 4u; i++) {
        for (uint j = 0u; j < 4u; j++) {
            acc[i][j] = 0.0;
        }
    }
    bool ta = (pc.flags & FLAG_TRANS_A) != 0u;
    bool tb = (pc.flags & FLAG_TRANS_B) != 0u;
    for (uint k0 = 0u; k0 < pc.k; k0 += KT) {
        // 1024 elements of each slab, 4 per invocation; the fast index follows memory.
        for (uint e = 0u; e < 4u; e++) {
            uint idx = lid + e * 256u;
            uint r, kk;
            if (ta) { kk = idx / TILE; r = idx % TILE; } else { r = idx / KT; kk = idx % KT; }
            s_a[kk][r] = load_a(base_a, row0 + r, k0 + kk);
            uint cc, kb;
            if (tb) { cc = idx / KT; kb = idx % KT; } else { kb = idx / TILE; cc = idx % TILE; }
            s_b[kb][cc] = load_b(base_b, k0 + kb, col0 + cc);
        }
        barrier();
        for (uint kk = 0u; kk < KT; kk++) {
            float av[4], bv[4];
            for (uint i = 0u; i < 4u; i++) {
                av[i] = s_a[kk][ty + 16u * i];
                bv[i] = s_b[kk][tx + 16u * i];
            }
            for (uint i = 0u; i < 4u; i++) {
                for (uint j = 0u; j < 4u; j++) {
                    acc[i][j] = fma(av[i], bv[j], acc[i][j]);
                }
            }
        }
        barrier();
    }
    uint base_c = pc.off_c + batch * pc.stride_c;
    for (uint i = 0u; i < 4u; i++) {
        uint row = row0 + ty + 16u * i;
        if (row >= pc.m) {
            continue;
        }
        for (uint j = 0u; j < 4u; j++) {
            uint col = col0 + tx + 16u * j;
            if (col >= pc.n) {
                continue;
            }
            uint ci = base_c + row * pc.ldc + col;
            c.v[ci] = epilogue(acc[i][j], row, col, ci);
        }
    }
}
#endif
