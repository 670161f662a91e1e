#version 450
// Projection: one invocation per Gaussian (64 per workgroup, no shared memory).
// Transforms the mean to camera space, culls Gaussians before the near plane, with
// non-finite parameters, a degenerate 2D covariance or no pixel on screen; builds the 3D
// covariance from log-scales and the (normalised) quaternion, projects it with the EWA
// Jacobian (x/z, y/z clamped to 1.3× the field of view as gsplat does), adds the 0.3 px²
// dilation, and writes the conic, the 2D mean, depth, the 3σ radius, the rectangle of
// 16×16 tiles it touches and their count (the input of the tile scan), σ(opacity) and the
// view-dependent colour from SH (degree ≤ 3, c = 0.5 + Σ, clamped at 0). A culled
// Gaussian writes radius 0 and tile count 0.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "gaussian.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    vec4 view0;       // world-to-camera rows: (R row, t)
    vec4 view1;
    vec4 view2;
    vec4 intrinsics;  // fx, fy, cx, cy
    uint width;
    uint height;
    uint num_gaussians;
    uint sh_degree;   // active degree, ≤ the stored one
    uint sh_coeffs;   // stored coefficients per colour channel, (degree + 1)²
    uint tiles_x;
    uint tiles_y;
    float near_plane;
} pc;

layout(set = 0, binding = 0) readonly buffer Means { float v[]; } means;          // [N][3]
layout(set = 0, binding = 1) readonly buffer LogScales { float v[]; } log_scales; // [N][3]
layout(set = 0, binding = 2) readonly buffer Quats { float v[]; } quats;          // [N][4] w x y z
layout(set = 0, binding = 3) readonly buffer OpacityLogits { float v[]; } opacity_logits; // [N]
layout(set = 0, binding = 4) readonly buffer Sh { float v[]; } sh;                // [N][K][3]
layout(set = 0, binding = 5) writeonly buffer Xy { float v[]; } xy;               // [N][2]
layout(set = 0, binding = 6) writeonly buffer Conic { float v[]; } conic;         // [N][3]
layout(set = 0, binding = 7) writeonly buffer Rgb { float v[]; } rgb;             // [N][3]
layout(set = 0, binding = 8) writeonly buffer Opacity { float v[]; } opacity;     // [N]
layout(set = 0, binding = 9) writeonly buffer Depth { float v[]; } depth;         // [N]
layout(set = 0, binding = 10) writeonly buffer Radius { uint v[]; } radius;       // [N]
layout(set = 0, binding = 11) writeonly buffer TileRect { uvec4 v[]; } tile_rect; // [N] x0 y0 x1 y1
layout(set = 0, binding = 12) writeonly buffer TileCount { uint v[]; } tile_count; // [N]

vec3 load3(uint i, bool scales) {
    return scales ? vec3(log_scales.v[3u * i], log_scales.v[3u * i + 1u], log_scales.v[3u * i + 2u])
                  : vec3(means.v[3u * i], means.v[3u * i + 1u], means.v[3u * i + 2u]);
}

vec3 sh_colour(uint i, vec3 dir) {
    uint base = i * pc.sh_coeffs * 3u;
#define C(k) vec3(sh.v[base + 3u * (k)], sh.v[base + 3u * (k) + 1u], sh.v[base + 3u * (k) + 2u])
    vec3 c = SH_C0 * C(0u);
    if (pc.sh_degree >= 1u) {
        float x = dir.x, y = dir.y, z = dir.z;
        c += SH_C1 * (-y * C(1u) + z * C(2u) - x * C(3u));
        if (pc.sh_degree >= 2u) {
            float xx = x * x, yy = y * y, zz = z * z, xy_ = x * y, yz = y * z, xz = x * z;
            c += SH_C2[0] * xy_ * C(4u) + SH_C2[1] * yz * C(5u) + SH_C2[2] * (2.0 * zz - xx - yy) * C(6u)
               + SH_C2[3] * xz * C(7u) + SH_C2[4] * (xx - yy) * C(8u);
            if (pc.sh_degree >= 3u) {
                c += SH_C3[0] * y * (3.0 * xx - yy) * C(9u) + SH_C3[1] * xy_ * z * C(10u)
                   + SH_C3[2] * y * (4.0 * zz - xx - yy) * C(11u)
                   + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * C(12u)
                   + SH_C3[4] * x * (4.0 * zz - xx - yy) * C(13u) + SH_C3[5] * z * (xx - yy) * C(14u)
                   + SH_C3[6] * x * (xx - 3.0 * yy) * C(15u);
            }
        }
    }
#undef C
    return max(c + 0.5, vec3(0.0));
}

void cull(uint i) {
    radius.v[i] = 0u;
    tile_count.v[i] = 0u;
    tile_rect.v[i] = uvec4(0u);
    xy.v[2u * i] = 0.0;
    xy.v[2u * i + 1u] = 0.0;
    conic.v[3u * i] = 0.0;
    conic.v[3u * i + 1u] = 0.0;
    conic.v[3u * i + 2u] = 0.0;
    rgb.v[3u * i] = 0.0;
    rgb.v[3u * i + 1u] = 0.0;
    rgb.v[3u * i + 2u] = 0.0;
    opacity.v[i] = 0.0;
    depth.v[i] = 0.0;
}

void main() {
    uint i = gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    if (i >= pc.num_gaussians) {
        return;
    }
    mat3 W = transpose(mat3(pc.view0.xyz, pc.view1.xyz, pc.view2.xyz));
    vec3 t = vec3(pc.view0.w, pc.view1.w, pc.view2.w);
    vec3 p = load3(i, false);
    vec3 ls = load3(i, true);
    vec4 q = vec4(quats.v[4u * i], quats.v[4u * i + 1u], quats.v[4u * i + 2u], quats.v[4u * i + 3u]);
    float ol = opacity_logits.v[i];
    vec3 pv = W * p + t;
    float qn = dot(q, q);
    if (!all_finite(p) || !all_finite(ls) || any(isnan(q)) || any(isinf(q)) || isnan(ol)
        || !(pv.z >= pc.near_plane) || !(qn > 1e-20)) {
        cull(i);
        return;
    }
    // Scales are clamped so that exp() stays finite; such Gaussians then cull as off-screen.
    vec3 s = exp(clamp(ls, vec3(-30.0), vec3(30.0)));
    mat3 M = quat_to_mat(q * inversesqrt(qn)) * mat3(s.x, 0.0, 0.0, 0.0, s.y, 0.0, 0.0, 0.0, s.z);
    mat3 cov_cam = W * (M * transpose(M)) * transpose(W);

    float fx = pc.intrinsics.x, fy = pc.intrinsics.y, cx = pc.intrinsics.z, cy = pc.intrinsics.w;
    float tan_fx = 0.5 * float(pc.width) / fx, tan_fy = 0.5 * float(pc.height) / fy;
    float lim_xp = (float(pc.width) - cx) / fx + 0.3 * tan_fx;
    float lim_xn = cx / fx + 0.3 * tan_fx;
    float lim_yp = (float(pc.height) - cy) / fy + 0.3 * tan_fy;
    float lim_yn = cy / fy + 0.3 * tan_fy;
    float rz = 1.0 / pv.z;
    float tx = pv.z * min(lim_xp, max(-lim_xn, pv.x * rz));
    float ty = pv.z * min(lim_yp, max(-lim_yn, pv.y * rz));
    // J is 2×3; as a GLSL mat3x2 (3 columns of vec2).
    mat3x2 J = mat3x2(vec2(fx * rz, 0.0), vec2(0.0, fy * rz), vec2(-fx * tx * rz * rz, -fy * ty * rz * rz));
    mat2 cov2 = J * cov_cam * transpose(J);
    float a = cov2[0][0] + EPS2D, b = cov2[0][1], c = cov2[1][1] + EPS2D;
    float det = a * c - b * b;
    if (!(det > 0.0)) {
        cull(i);
        return;
    }
    float mid = 0.5 * (a + c);
    float lambda = mid + sqrt(max(0.01, mid * mid - det));
    float r = ceil(3.0 * sqrt(lambda));
    vec2 m = vec2(fx * pv.x * rz + cx, fy * pv.y * rz + cy);
    if (!(r > 0.0) || isinf(r) || m.x + r <= 0.0 || m.x - r >= float(pc.width) || m.y + r <= 0.0
        || m.y - r >= float(pc.height) || isinf(m.x) || isinf(m.y)) {
        cull(i);
        return;
    }
    uvec4 rect = uvec4(
        uint(clamp(floor((m.x - r) / float(TILE)), 0.0, float(pc.tiles_x))),
        uint(clamp(floor((m.y - r) / float(TILE)), 0.0, float(pc.tiles_y))),
        uint(clamp(ceil((m.x + r) / float(TILE)), 0.0, float(pc.tiles_x))),
        uint(clamp(ceil((m.y + r) / float(TILE)), 0.0, float(pc.tiles_y))));
    uint count = (rect.z - rect.x) * (rect.w - rect.y);
    if (count == 0u) {
        cull(i);
        return;
    }
    vec3 cam = -(transpose(W) * t);
    vec3 dir = p - cam;
    float dl = length(dir);
    vec3 colour = sh_colour(i, dl > 0.0 ? dir / dl : vec3(0.0, 0.0, 1.0));
    if (!all_finite(colour)) {
        cull(i);
        return;
    }

    radius.v[i] = uint(r);
    tile_count.v[i] = count;
    tile_rect.v[i] = rect;
    xy.v[2u * i] = m.x;
    xy.v[2u * i + 1u] = m.y;
    conic.v[3u * i] = c / det;
    conic.v[3u * i + 1u] = -b / det;
    conic.v[3u * i + 2u] = a / det;
    rgb.v[3u * i] = colour.x;
    rgb.v[3u * i + 1u] = colour.y;
    rgb.v[3u * i + 2u] = colour.z;
    opacity.v[i] = sigmoid(clamp(ol, -80.0, 80.0));
    depth.v[i] = pv.z;
}
