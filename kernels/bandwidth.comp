#version 450
// Memory ceilings for benchmarks (`sago-bench sort` reads the radix sort's bytes per pass
// against them): one invocation moves one 32-bit word, 256 invocations per workgroup,
// 2D grid. Default: dst[i] = src[i], consecutive addresses across the lanes (a streaming
// copy). Variant `vec4`: one invocation moves 4 consecutive words as one uvec4; `u64`: 2 as
// one uint64_t (needs shaderInt64); `vec4_loop`: as `vec4` from a fixed grid, each
// invocation striding over the buffer. Variant
// `gather`: dst[i] = src[idx[i]]; variant `scatter`: dst[idx[i]] = src[i]. With idx a
// random permutation these are the sort's data-dependent reads and writes, the pattern a
// CPU device runs as a loop over the lanes.
#extension GL_GOOGLE_include_directive : require
#ifdef U64
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#endif
#include "common.glsl"
// @variant vec4: VEC4=1
// @variant gather: GATHER=1
// @variant scatter: SCATTER=1
// @variant vec4_loop: VEC4=1 LOOP=1
// @variant u64: U64=1

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint count;  // invocations that move data (words, or uvec4s with `vec4`)
} pc;

#ifdef U64
layout(set = 0, binding = 0) readonly buffer Src { uint64_t v[]; } src;   // [count]
layout(set = 0, binding = 1) writeonly buffer Dst { uint64_t v[]; } dst;  // [count]
#elif defined(VEC4)
layout(set = 0, binding = 0) readonly buffer Src { uvec4 v[]; } src;   // [count]
layout(set = 0, binding = 1) writeonly buffer Dst { uvec4 v[]; } dst;  // [count]
#else
layout(set = 0, binding = 0) readonly buffer Src { uint v[]; } src;    // [count]
layout(set = 0, binding = 1) writeonly buffer Dst { uint v[]; } dst;   // [count]
#endif
#if defined(GATHER) || defined(SCATTER)
layout(set = 0, binding = 2) readonly buffer Idx { uint v[]; } idx;    // [count], < count
#endif

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
#ifdef LOOP
    uint stride = gl_NumWorkGroups.x * gl_NumWorkGroups.y * gl_WorkGroupSize.x;
    for (; i < pc.count; i += stride) {
        dst.v[i] = src.v[i];
    }
    return;
#endif
    if (i >= pc.count) {
        return;
    }
#if defined(GATHER)
    dst.v[i] = src.v[idx.v[i]];
#elif defined(SCATTER)
    dst.v[idx.v[i]] = src.v[i];
#else
    dst.v[i] = src.v[i];
#endif
}
