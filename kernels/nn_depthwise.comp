#version 450
// Depthwise 2D convolution (one k×k filter per channel, groups = channels): images
// [batch][C][H][W] → [batch][C][Ho][Wo], y = act(Σ_{dy,dx} w[c][dy][dx] · x[c][iy][ix] + b[c])
// with iy = oy·stride + dy − pad_top, ix = ox·stride + dx − pad_left and zero outside the
// image, so that both symmetric padding and TensorFlow's "same" padding (one more row and
// column after than before at stride 2 on even sizes, as EfficientNet's convolutions pad)
// are one kernel. One invocation per output row segment (plane = b·C + c, oy): it decodes
// its indices once, keeps the plane's k×k weights (k ≤ 7) in registers and writes the Wo
// outputs of the row, looping over the kernel rows that fall inside the image. 256
// invocations per workgroup, 2D grid; nothing in shared memory. The decoding uses
// `div_small` (common.glsl), as nn_im2col does. CPU twin: reference::nn::depthwise.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "nn.glsl"

layout(local_size_x = 256) in;

const uint MAX_K = 7u;

layout(push_constant) uniform Push {
    uint planes;    // batch · C
    uint channels;  // C
    uint height;
    uint width;
    uint kernel;    // k ≤ MAX_K
    uint stride;
    uint pad_top;
    uint pad_left;
    uint out_h;
    uint out_w;
    uint has_bias;
    uint act;       // ACT_* of nn.glsl
} pc;

layout(set = 0, binding = 0) readonly buffer Src { float v[]; } src;      // [batch][C][H][W]
layout(set = 0, binding = 1) readonly buffer Weight { float v[]; } weight; // [C][k][k]
layout(set = 0, binding = 2) readonly buffer Bias { float v[]; } bias;     // [C]
layout(set = 0, binding = 3) writeonly buffer Dst { float v[]; } dst;     // [batch][C][Ho][Wo]

void main() {
    uint i = flat_workgroup_id() * 256u + gl_LocalInvocationID.x;
    if (i >= pc.planes * pc.out_h) {
        return;
    }
    // i = plane·Ho + oy
    uint plane = div_small(i, pc.out_h), oy = i - plane * pc.out_h;
    uint c = plane - div_small(plane, pc.channels) * pc.channels;
    uint k = pc.kernel;
    float w[MAX_K * MAX_K];
    for (uint j = 0u; j < k * k; j++) {
        w[j] = weight.v[c * k * k + j];
    }
    float b0 = pc.has_bias != 0u ? bias.v[c] : 0.0;
    int iy0 = int(oy * pc.stride) - int(pc.pad_top);
    // Kernel rows inside the image: dy in [dy_lo, dy_hi).
    int dy_lo = max(0, -iy0);
    int dy_hi = min(int(k), int(pc.height) - iy0);
    uint base = plane * pc.height * pc.width;
    uint dst_row = i * pc.out_w;
    for (uint ox = 0u; ox < pc.out_w; ox++) {
        int ix0 = int(ox * pc.stride) - int(pc.pad_left);
        int dx_lo = max(0, -ix0);
        int dx_hi = min(int(k), int(pc.width) - ix0);
        float acc = b0;
        for (int dy = dy_lo; dy < dy_hi; dy++) {
            uint row = base + uint(iy0 + dy) * pc.width;
            for (int dx = dx_lo; dx < dx_hi; dx++) {
                acc += w[uint(dy) * k + uint(dx)] * src.v[row + uint(ix0 + dx)];
            }
        }
        dst.v[dst_row + ox] = nn_act(acc, pc.act);
    }
}
