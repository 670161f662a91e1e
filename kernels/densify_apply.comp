#version 450
// Densification, compaction of one parameter group: one invocation per scalar of the
// source group (256 per workgroup, 2D grid; Gaussian i = index / stride, component
// index % stride). Surviving slots of Gaussian i go to offsets[i] and the next index
// (exclusive scan of the slot counts), so the output is compact and keeps the original
// order. Modes: parameters are copied to both slots; Adam moments are kept for an
// original and zeroed for a clone or a child (as new parameters start with fresh moments);
// log-scales of split children shrink by ln 1.6. Variant `means`: split children are drawn
// from N(mean, R S² Rᵀ) with normals from a per-(seed, Gaussian, child) hash, so a run is
// reproducible. Variant `f16`: writes an f16 copy (the rendered features).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
// @variant means: MEANS=1
// @variant f16: OUT_F16=1
#ifdef OUT_F16
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#endif
#ifdef MEANS
#include "gaussian.glsl"
#endif

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint count;   // source scalars: Gaussians × stride
    uint stride;  // scalars per Gaussian
    uint mode;    // 0 parameter, 1 Adam moment, 2 log-scale
    uint seed;
    float split_log_shrink;  // ln 1.6
} pc;

layout(set = 0, binding = 0) readonly buffer Src { float v[]; } src;           // [N][stride]
layout(set = 0, binding = 1) readonly buffer Decision { uint v[]; } decision;  // [N]
layout(set = 0, binding = 2) readonly buffer Offsets { uint v[]; } offsets;    // [N]
#ifdef OUT_F16
layout(set = 0, binding = 3) writeonly buffer Dst { float16_t v[]; } dst;      // [N'][stride]
#else
layout(set = 0, binding = 3) writeonly buffer Dst { float v[]; } dst;          // [N'][stride]
#endif
#ifdef MEANS
layout(set = 0, binding = 4) readonly buffer LogScales { float v[]; } log_scales; // [N][3]
layout(set = 0, binding = 5) readonly buffer Quats { float v[]; } quats;          // [N][4]
#endif

const uint KIND_MASK = 3u;
const uint KIND_SPLIT = 2u;
const uint KEEP_A = 4u;
const uint KEEP_B = 8u;

#ifdef MEANS
// PCG-style integer hash (Jarzynski & Olano 2020): well mixed, cheap, stateless.
uint hash(uint v) {
    uint s = v * 747796405u + 2891336453u;
    uint w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

float uniform01(inout uint h) {
    h = hash(h);
    return (float(h >> 8u) + 0.5) * (1.0 / 16777216.0);
}

// Offset of child `c` of Gaussian i: R(q) · (s ⊙ z), z ~ N(0, I) by Box–Muller.
vec3 child_offset(uint i, uint c) {
    uint h = hash(pc.seed ^ hash(2u * i + c));
    float u1 = uniform01(h), u2 = uniform01(h), u3 = uniform01(h), u4 = uniform01(h);
    float r1 = sqrt(-2.0 * log(u1)), r2 = sqrt(-2.0 * log(u3));
    const float TAU = 6.283185307179586;
    vec3 z = vec3(r1 * cos(TAU * u2), r1 * sin(TAU * u2), r2 * cos(TAU * u4));
    vec3 s = exp(vec3(log_scales.v[3u * i], log_scales.v[3u * i + 1u], log_scales.v[3u * i + 2u]));
    vec4 q = vec4(quats.v[4u * i], quats.v[4u * i + 1u], quats.v[4u * i + 2u], quats.v[4u * i + 3u]);
    float qn = length(q);
    q = qn > 0.0 ? q / qn : vec4(1.0, 0.0, 0.0, 0.0);
    return quat_to_mat(q) * (s * z);
}
#endif

void store(uint slot, uint j, float x) {
#ifdef OUT_F16
    dst.v[slot * pc.stride + j] = float16_t(x);
#else
    dst.v[slot * pc.stride + j] = x;
#endif
}

void main() {
    uint idx = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (idx >= pc.count) {
        return;
    }
    uint i = idx / pc.stride, j = idx % pc.stride;
    uint d = decision.v[i];
    if ((d & (KEEP_A | KEEP_B)) == 0u) {
        return;
    }
    bool split = (d & KIND_MASK) == KIND_SPLIT;
    float x = src.v[idx];
    float a = x, b = x;
    if (pc.mode == 1u) {
        a = split ? 0.0 : x;
        b = 0.0;
    } else if (pc.mode == 2u && split) {
        a = x - pc.split_log_shrink;
        b = a;
    }
#ifdef MEANS
    if (split) {
        a = x + child_offset(i, 0u)[j];
        b = x + child_offset(i, 1u)[j];
    }
#endif
    uint o = offsets.v[i];
    if ((d & KEEP_A) != 0u) {
        store(o, j, a);
        o += 1u;
    }
    if ((d & KEEP_B) != 0u) {
        store(o, j, b);
    }
}
