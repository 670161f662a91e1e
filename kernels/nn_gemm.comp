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
// Variants `direct*` (the default on CPU devices): the same tile and 4×4 blocks with the
// operands read straight from the buffers, no staging and no barriers. On a CPU the caches
// do the staging, and llvmpipe's barriers (a coroutine switch per SIMD group) cost more
// than they save: measured 1.5× faster on f32 with llvmpipe (`sago-bench gemm`).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"
// @variant f16: A_F16=1 B_F16=1
// @variant wf16: B_F16=1
// @variant gemv: GEMV=1
// @variant direct: DIRECT=1
// @variant direct_f16: DIRECT=1 A_F16=1 B_F16=1
// @variant direct_wf16: DIRECT=1 B_F16=1

#if defined(A_F16) || defined(B_F16)
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#endif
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

#ifdef GEMV
layout(local_size_x = 64) in;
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

layout(set = 0, binding = 0) readonly buffer A { A_T v[]; } a;       // op(A): [batch][m][k]
layout(set = 0, binding = 1) readonly buffer B { B_T v[]; } b;       // op(B): [batch][k][n]
layout(set = 0, binding = 2) readonly buffer Bias { float v[]; } bias; // [n] or [m]
layout(set = 0, binding = 3) buffer C { float v[]; } c;              // [batch][m][n]

#if !defined(GEMV) && !defined(DIRECT)
shared float s_a[KT][TILE + 1u];
shared float s_b[KT][TILE + 1u];
#endif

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

#ifdef GEMV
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
#elif defined(DIRECT)
void main() {
    uint batch = gl_WorkGroupID.z;
    uint row0 = gl_WorkGroupID.y * TILE;
    uint col0 = gl_WorkGroupID.x * TILE;
    uint tx = gl_LocalInvocationID.x, ty = gl_LocalInvocationID.y;
    uint base_a = pc.off_a + batch * pc.stride_a;
    uint base_b = pc.off_b + batch * pc.stride_b;
    bool ta = (pc.flags & FLAG_TRANS_A) != 0u;
    bool tb = (pc.flags & FLAG_TRANS_B) != 0u;
    // Out-of-range rows and columns read a clamped in-range element and are never stored,
    // so the k loop has no bounds tests.
    uint ia[4], ib[4];
    uint sa = ta ? pc.lda : 1u, sb = tb ? 1u : pc.ldb;
    for (uint i = 0u; i < 4u; i++) {
        uint r = min(row0 + ty + 16u * i, pc.m - 1u);
        ia[i] = base_a + (ta ? r : r * pc.lda);
        uint cc = min(col0 + tx + 16u * i, pc.n - 1u);
        ib[i] = base_b + (tb ? cc * pc.ldb : cc);
    }
    float acc[4][4];
    for (uint i = 0u; i < 4u; i++) {
        for (uint j = 0u; j < 4u; j++) {
            acc[i][j] = 0.0;
        }
    }
    for (uint kk = 0u; kk < pc.k; kk++) {
        float av[4], bv[4];
        for (uint i = 0u; i < 4u; i++) {
            av[i] = float(a.v[ia[i] + kk * sa]);
            bv[i] = float(b.v[ib[i] + kk * sb]);
        }
        for (uint i = 0u; i < 4u; i++) {
            for (uint j = 0u; j < 4u; j++) {
                acc[i][j] = fma(av[i], bv[j], acc[i][j]);
            }
        }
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
