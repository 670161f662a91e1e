#version 450
// Bilinear resize of planes [planes][H][W] → [planes][Ho][Wo] with half-pixel centres
// (PyTorch interpolate, align_corners = False): source coordinate (o + 0.5) · H/Ho − 0.5,
// clamped at 0, neighbours clamped at the last row/column. One invocation per output
// element, 256 per workgroup, 2D grid.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x = 256) in;

layout(push_constant) uniform Push {
    uint planes;
    uint height;
    uint width;
    uint out_h;
    uint out_w;
} pc;

layout(set = 0, binding = 0) readonly buffer Src { float v[]; } src;  // [planes][H][W]
layout(set = 0, binding = 1) writeonly buffer Dst { float v[]; } dst; // [planes][Ho][Wo]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    uint hw = pc.out_h * pc.out_w;
    if (i >= pc.planes * hw) {
        return;
    }
    uint p = i / hw, rest = i - p * hw;
    uint oy = rest / pc.out_w, ox = rest - oy * pc.out_w;
    float sy = max((float(oy) + 0.5) * float(pc.height) / float(pc.out_h) - 0.5, 0.0);
    float sx = max((float(ox) + 0.5) * float(pc.width) / float(pc.out_w) - 0.5, 0.0);
    uint y0 = min(uint(sy), pc.height - 1u), x0 = min(uint(sx), pc.width - 1u);
    uint y1 = min(y0 + 1u, pc.height - 1u), x1 = min(x0 + 1u, pc.width - 1u);
    float fy = sy - float(y0), fx = sx - float(x0);
    uint base = p * pc.height * pc.width;
    float top = mix(src.v[base + y0 * pc.width + x0], src.v[base + y0 * pc.width + x1], fx);
    float bot = mix(src.v[base + y1 * pc.width + x0], src.v[base + y1 * pc.width + x1], fx);
    dst.v[i] = mix(top, bot, fy);
}
