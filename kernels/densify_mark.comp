#version 450
// Densification decision: one invocation per Gaussian (256 per workgroup, 2D grid). A
// Gaussian whose mean view-space gradient reaches the threshold is cloned when its largest
// scale is at most clone_scale, else split in two children with scales ÷ 1.6. Pruning
// (opacity below the minimum; with the size tests on, a screen radius above max_radius or a
// largest scale above big_scale) applies to what survives: the original, a clone (its
// screen radius is not known yet, so only opacity and world size), or each child (world
// size at the reduced scale). Writes the decision bits and the number of output slots
// (0, 1 or 2), which an exclusive scan turns into output offsets.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint count;             // Gaussians
    uint grow;              // 0: prune only
    uint size_tests;        // 1: also prune by screen radius and world size
    uint max_radius;        // px
    float grad_threshold;   // mean NDC gradient norm
    float clone_scale;      // world units
    float big_scale;        // world units
    float min_opacity_logit;
    float split_log_shrink; // ln 1.6
} pc;

layout(set = 0, binding = 0) readonly buffer GradSum { float v[]; } grad_sum;     // [N]
layout(set = 0, binding = 1) readonly buffer Seen { uint v[]; } seen;             // [N]
layout(set = 0, binding = 2) readonly buffer MaxRadius { uint v[]; } max_radius;  // [N]
layout(set = 0, binding = 3) readonly buffer LogScales { float v[]; } log_scales; // [N][3]
layout(set = 0, binding = 4) readonly buffer Opacity { float v[]; } opacity;      // [N] logits
layout(set = 0, binding = 5) writeonly buffer Decision { uint v[]; } decision;    // [N]
layout(set = 0, binding = 6) writeonly buffer Slots { uint v[]; } slots;          // [N]

// Decision bits (mirrored in engine/src/densify.rs).
const uint KIND_CLONE = 1u;
const uint KIND_SPLIT = 2u;
const uint KEEP_A = 4u;  // first slot: the original, or the first child
const uint KEEP_B = 8u;  // second slot: the clone, or the second child

void main() {
    uint i = flat_workgroup_id() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (i >= pc.count) {
        return;
    }
    uint n_seen = seen.v[i];
    float grad = n_seen > 0u ? grad_sum.v[i] / float(n_seen) : 0.0;
    float ls = max(log_scales.v[3u * i], max(log_scales.v[3u * i + 1u], log_scales.v[3u * i + 2u]));
    float big_log = log(pc.big_scale);
    bool low_opacity = !(opacity.v[i] >= pc.min_opacity_logit);
    bool too_big = pc.size_tests != 0u && ls > big_log;
    bool too_wide = pc.size_tests != 0u && max_radius.v[i] > pc.max_radius;
    bool dense = pc.grow != 0u && grad >= pc.grad_threshold;
    uint d;
    if (dense && ls <= log(pc.clone_scale)) {
        d = KIND_CLONE;
        if (!(low_opacity || too_big || too_wide)) d |= KEEP_A;
        if (!(low_opacity || too_big)) d |= KEEP_B;
    } else if (dense) {
        d = KIND_SPLIT;
        bool child_big = pc.size_tests != 0u && ls - pc.split_log_shrink > big_log;
        if (!(low_opacity || child_big)) d |= KEEP_A | KEEP_B;
    } else {
        d = (low_opacity || too_big || too_wide) ? 0u : KEEP_A;
    }
    decision.v[i] = d;
    slots.v[i] = ((d & KEEP_A) != 0u ? 1u : 0u) + ((d & KEEP_B) != 0u ? 1u : 0u);
}
