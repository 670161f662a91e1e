#version 450
// col2im, the backward of nn_im2col: the gradient of images [batch][C][H][W] from the
// gradient of columns [batch][C·kh·kw][Ho·Wo]. Gather form, no atomics: one invocation per
// image element sums the column entries that read it, (dy, dx) over the window with
// oy = (iy + pad − dy)/stride when that divides exactly and lies in the output.
// With `accumulate` dst is added to. 256 invocations per workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint batch;
    uint channels;
    uint height;
    uint width;
    uint kh;
    uint kw;
    uint stride;
    uint pad;
    uint out_h;
    uint out_w;
    uint accumulate;
} pc;

layout(set = 0, binding = 0) readonly buffer Cols { float v[]; } cols; // [batch][C·kh·kw][Ho·Wo]
layout(set = 0, binding = 1) buffer Dst { float v[]; } dst;            // [batch][C][H][W]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    uint plane = pc.height * pc.width;
    if (i >= pc.batch * pc.channels * plane) {
        return;
    }
    uint bc = i / plane, rest = i - bc * plane;
    uint b = bc / pc.channels, c = bc - b * pc.channels;
    int iy = int(rest / pc.width), ix = int(rest % pc.width);
    uint hw = pc.out_h * pc.out_w;
    uint rows = pc.channels * pc.kh * pc.kw;
    int st = int(pc.stride);
    float acc = 0.0;
    for (uint dy = 0u; dy < pc.kh; dy++) {
        int ty = iy + int(pc.pad) - int(dy);
        if (ty < 0 || ty % st != 0 || ty / st >= int(pc.out_h)) {
            continue;
        }
        uint oy = uint(ty / st);
        for (uint dx = 0u; dx < pc.kw; dx++) {
            int tx = ix + int(pc.pad) - int(dx);
            if (tx < 0 || tx % st != 0 || tx / st >= int(pc.out_w)) {
                continue;
            }
            uint ox = uint(tx / st);
            uint r = (c * pc.kh + dy) * pc.kw + dx;
            acc += cols.v[(b * rows + r) * hw + oy * pc.out_w + ox];
        }
    }
    if (pc.accumulate != 0u) {
        acc += dst.v[i];
    }
    dst.v[i] = acc;
}
