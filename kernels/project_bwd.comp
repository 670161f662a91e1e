#version 450
// Projection backward: one invocation per Gaussian (64 per workgroup, no shared memory).
// Recomputes the forward projection of Gaussian i and chains the 2D gradients (mean2D,
// conic, opacity, colour) to its 3D parameters: mean (through the projected mean, the EWA
// Jacobian and the SH view direction), log-scales and quaternion (through the 3D
// covariance and the normalisation of q), opacity logit (through the sigmoid) and every
// SH coefficient. Culled Gaussians (radius 0) get zero gradients. Matrix conventions as in
// project.comp: GLSL matrices are column-major, W maps world to camera.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "gaussian.glsl"

layout(local_size_x = 64) in;

layout(push_constant) uniform Push {
    vec4 view0;
    vec4 view1;
    vec4 view2;
    vec4 intrinsics;
    uint width;
    uint height;
    uint num_gaussians;
    uint sh_degree;
    uint sh_coeffs;
    uint tiles_x;
    uint tiles_y;
    float near_plane;
} pc;

layout(set = 0, binding = 0) readonly buffer Means { float v[]; } means;            // [N][3]
layout(set = 0, binding = 1) readonly buffer LogScales { float v[]; } log_scales;   // [N][3]
layout(set = 0, binding = 2) readonly buffer Quats { float v[]; } quats;            // [N][4]
layout(set = 0, binding = 3) readonly buffer OpacityLogits { float v[]; } opacity_logits; // [N]
layout(set = 0, binding = 4) readonly buffer Sh { float v[]; } sh;                  // [N][K][3]
layout(set = 0, binding = 5) readonly buffer Radius { uint v[]; } radius;           // [N]
layout(set = 0, binding = 6) readonly buffer GXy { float v[]; } g_xy;               // [N][2]
layout(set = 0, binding = 7) readonly buffer GConic { float v[]; } g_conic;         // [N][3]
layout(set = 0, binding = 8) readonly buffer GOpacity { float v[]; } g_opacity;     // [N]
layout(set = 0, binding = 9) readonly buffer GRgb { float v[]; } g_rgb;             // [N][3]
layout(set = 0, binding = 10) writeonly buffer GMeans { float v[]; } g_means;       // [N][3]
layout(set = 0, binding = 11) writeonly buffer GLogScales { float v[]; } g_log_scales; // [N][3]
layout(set = 0, binding = 12) writeonly buffer GQuats { float v[]; } g_quats;       // [N][4]
layout(set = 0, binding = 13) writeonly buffer GOpacityLogits { float v[]; } g_opacity_logits; // [N]
layout(set = 0, binding = 14) writeonly buffer GSh { float v[]; } g_sh;             // [N][K][3]

// SH basis values (k = 0..15) and their derivatives with respect to the unit direction.
void sh_basis(vec3 d, out float b[16], out vec3 db[16]) {
    float x = d.x, y = d.y, z = d.z;
    float xx = x * x, yy = y * y, zz = z * z;
    b[0] = SH_C0; db[0] = vec3(0.0);
    b[1] = -SH_C1 * y; db[1] = vec3(0.0, -SH_C1, 0.0);
    b[2] = SH_C1 * z; db[2] = vec3(0.0, 0.0, SH_C1);
    b[3] = -SH_C1 * x; db[3] = vec3(-SH_C1, 0.0, 0.0);
    b[4] = SH_C2[0] * x * y; db[4] = SH_C2[0] * vec3(y, x, 0.0);
    b[5] = SH_C2[1] * y * z; db[5] = SH_C2[1] * vec3(0.0, z, y);
    b[6] = SH_C2[2] * (2.0 * zz - xx - yy); db[6] = SH_C2[2] * vec3(-2.0 * x, -2.0 * y, 4.0 * z);
    b[7] = SH_C2[3] * x * z; db[7] = SH_C2[3] * vec3(z, 0.0, x);
    b[8] = SH_C2[4] * (xx - yy); db[8] = SH_C2[4] * vec3(2.0 * x, -2.0 * y, 0.0);
    b[9] = SH_C3[0] * y * (3.0 * xx - yy); db[9] = SH_C3[0] * vec3(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0);
    b[10] = SH_C3[1] * x * y * z; db[10] = SH_C3[1] * vec3(y * z, x * z, x * y);
    b[11] = SH_C3[2] * y * (4.0 * zz - xx - yy);
    db[11] = SH_C3[2] * vec3(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z);
    b[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
    db[12] = SH_C3[3] * vec3(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy);
    b[13] = SH_C3[4] * x * (4.0 * zz - xx - yy);
    db[13] = SH_C3[4] * vec3(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z);
    b[14] = SH_C3[5] * z * (xx - yy); db[14] = SH_C3[5] * vec3(2.0 * x * z, -2.0 * y * z, xx - yy);
    b[15] = SH_C3[6] * x * (xx - 3.0 * yy); db[15] = SH_C3[6] * vec3(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0);
}

void main() {
    uint i = gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    if (i >= pc.num_gaussians) {
        return;
    }
    uint K = pc.sh_coeffs;
    if (radius.v[i] == 0u) {
        for (uint c = 0u; c < 3u; c++) {
            g_means.v[3u * i + c] = 0.0;
            g_log_scales.v[3u * i + c] = 0.0;
        }
        for (uint c = 0u; c < 4u; c++) {
            g_quats.v[4u * i + c] = 0.0;
        }
        g_opacity_logits.v[i] = 0.0;
        for (uint c = 0u; c < 3u * K; c++) {
            g_sh.v[i * 3u * K + c] = 0.0;
        }
        return;
    }
    mat3 W = transpose(mat3(pc.view0.xyz, pc.view1.xyz, pc.view2.xyz));
    vec3 t = vec3(pc.view0.w, pc.view1.w, pc.view2.w);
    vec3 p = vec3(means.v[3u * i], means.v[3u * i + 1u], means.v[3u * i + 2u]);
    vec3 ls = vec3(log_scales.v[3u * i], log_scales.v[3u * i + 1u], log_scales.v[3u * i + 2u]);
    vec4 q = vec4(quats.v[4u * i], quats.v[4u * i + 1u], quats.v[4u * i + 2u], quats.v[4u * i + 3u]);
    float ol = opacity_logits.v[i];
    vec3 pv = W * p + t;

    // Opacity logit.
    float s_op = sigmoid(clamp(ol, -80.0, 80.0));
    g_opacity_logits.v[i] = g_opacity.v[i] * s_op * (1.0 - s_op);

    // Colour: SH coefficients, and the view direction's share of the mean gradient.
    vec3 cam = -(transpose(W) * t);
    vec3 dvec = p - cam;
    float dl = length(dvec);
    vec3 dir = dl > 0.0 ? dvec / dl : vec3(0.0, 0.0, 1.0);
    float b[16];
    vec3 db[16];
    sh_basis(dir, b, db);
    uint nk = (pc.sh_degree + 1u) * (pc.sh_degree + 1u);
    vec3 raw = vec3(0.0);
    for (uint k = 0u; k < nk; k++) {
        raw += b[k] * vec3(sh.v[i * 3u * K + 3u * k], sh.v[i * 3u * K + 3u * k + 1u], sh.v[i * 3u * K + 3u * k + 2u]);
    }
    vec3 grgb = vec3(g_rgb.v[3u * i], g_rgb.v[3u * i + 1u], g_rgb.v[3u * i + 2u]);
    grgb *= vec3(greaterThan(raw + 0.5, vec3(0.0)));  // clamped channels pass no gradient
    vec3 g_dir = vec3(0.0);
    for (uint k = 0u; k < K; k++) {
        vec3 coef = vec3(sh.v[i * 3u * K + 3u * k], sh.v[i * 3u * K + 3u * k + 1u], sh.v[i * 3u * K + 3u * k + 2u]);
        bool used = k < nk;
        for (uint c = 0u; c < 3u; c++) {
            g_sh.v[i * 3u * K + 3u * k + c] = used ? b[k] * grgb[c] : 0.0;
        }
        if (used) {
            g_dir += dot(coef, grgb) * db[k];
        }
    }
    vec3 g_p = dl > 0.0 ? (g_dir - dir * dot(dir, g_dir)) / dl : vec3(0.0);

    // Recompute the projection.
    float qn = dot(q, q);
    float qlen = sqrt(qn);
    vec4 qh = q / qlen;
    vec3 s = exp(clamp(ls, vec3(-30.0), vec3(30.0)));
    mat3 R = quat_to_mat(qh);
    mat3 M = R * mat3(s.x, 0.0, 0.0, 0.0, s.y, 0.0, 0.0, 0.0, s.z);
    mat3 cov3 = M * transpose(M);
    mat3 C = W * cov3 * transpose(W);
    float fx = pc.intrinsics.x, fy = pc.intrinsics.y, cx = pc.intrinsics.z, cy = pc.intrinsics.w;
    float tan_fx = 0.5 * float(pc.width) / fx, tan_fy = 0.5 * float(pc.height) / fy;
    float lim_xp = (float(pc.width) - cx) / fx + 0.3 * tan_fx;
    float lim_xn = cx / fx + 0.3 * tan_fx;
    float lim_yp = (float(pc.height) - cy) / fy + 0.3 * tan_fy;
    float lim_yn = cy / fy + 0.3 * tan_fy;
    float z = pv.z, rz = 1.0 / z;
    float ux = pv.x * rz, uy = pv.y * rz;
    bool clamp_x = ux < -lim_xn || ux > lim_xp;
    bool clamp_y = uy < -lim_yn || uy > lim_yp;
    float tx = z * min(lim_xp, max(-lim_xn, ux));
    float ty = z * min(lim_yp, max(-lim_yn, uy));
    mat3x2 J = mat3x2(vec2(fx * rz, 0.0), vec2(0.0, fy * rz), vec2(-fx * tx * rz * rz, -fy * ty * rz * rz));
    mat2 cov2 = J * C * transpose(J);
    float a = cov2[0][0] + EPS2D, bb = cov2[0][1], c = cov2[1][1] + EPS2D;
    float det = a * c - bb * bb;
    mat2 Q = mat2(c, -bb, -bb, a) / det;  // conic matrix

    // Conic -> 2D covariance: dL/dΣ = -Q G Q, G the gradient as a symmetric matrix.
    vec3 gcon = vec3(g_conic.v[3u * i], g_conic.v[3u * i + 1u], g_conic.v[3u * i + 2u]);
    mat2 G = mat2(gcon.x, 0.5 * gcon.y, 0.5 * gcon.y, gcon.z);
    mat2 gS = -(Q * G * Q);
    // 2D covariance -> camera covariance and Jacobian.
    mat3 gC = transpose(J) * gS * J;
    mat3x2 gJ = 2.0 * gS * J * C;

    // Jacobian -> camera-space mean (clamped coordinates pass no x / y gradient).
    vec3 g_pv = vec3(0.0);
    float gtx = gJ[2][0] * (-fx * rz * rz);
    float gty = gJ[2][1] * (-fy * rz * rz);
    g_pv.z += gJ[0][0] * (-fx * rz * rz) + gJ[1][1] * (-fy * rz * rz)
            + gJ[2][0] * (2.0 * fx * tx * rz * rz * rz) + gJ[2][1] * (2.0 * fy * ty * rz * rz * rz);
    if (clamp_x) {
        g_pv.z += gtx * min(lim_xp, max(-lim_xn, ux));
    } else {
        g_pv.x += gtx;
    }
    if (clamp_y) {
        g_pv.z += gty * min(lim_yp, max(-lim_yn, uy));
    } else {
        g_pv.y += gty;
    }
    // Projected mean.
    vec2 gm = vec2(g_xy.v[2u * i], g_xy.v[2u * i + 1u]);
    g_pv += vec3(fx * rz * gm.x, fy * rz * gm.y, -(fx * pv.x * gm.x + fy * pv.y * gm.y) * rz * rz);
    g_p += transpose(W) * g_pv;
    for (uint k = 0u; k < 3u; k++) {
        g_means.v[3u * i + k] = g_p[k];
    }

    // Camera covariance -> world covariance -> M = R S.
    mat3 gcov3 = transpose(W) * gC * W;
    mat3 gM = 2.0 * gcov3 * M;
    vec3 g_s = vec3(dot(R[0], gM[0]), dot(R[1], gM[1]), dot(R[2], gM[2]));
    for (uint k = 0u; k < 3u; k++) {
        bool inside = ls[k] > -30.0 && ls[k] < 30.0;
        g_log_scales.v[3u * i + k] = inside ? g_s[k] * s[k] : 0.0;
    }
    mat3 gR = mat3(gM[0] * s.x, gM[1] * s.y, gM[2] * s.z);
    // R(q̂) -> q̂ (gR[col][row]); entries as in quat_to_mat.
    float w = qh.x, x = qh.y, y = qh.z, zq = qh.w;
    float r00 = gR[0][0], r10 = gR[0][1], r20 = gR[0][2];
    float r01 = gR[1][0], r11 = gR[1][1], r21 = gR[1][2];
    float r02 = gR[2][0], r12 = gR[2][1], r22 = gR[2][2];
    vec4 gq;
    gq.x = 2.0 * (-zq * r01 + y * r02 + zq * r10 - x * r12 - y * r20 + x * r21);
    gq.y = 2.0 * (y * r01 + zq * r02 + y * r10 - w * r12 + zq * r20 + w * r21) - 4.0 * x * (r11 + r22);
    gq.z = 2.0 * (x * r01 + w * r02 + x * r10 + zq * r12 - w * r20 + zq * r21) - 4.0 * y * (r00 + r22);
    gq.w = 2.0 * (-w * r01 + x * r02 + w * r10 + y * r12 + x * r20 + y * r21) - 4.0 * zq * (r00 + r11);
    // Normalisation q̂ = q / |q|.
    vec4 g_q = (gq - qh * dot(qh, gq)) / qlen;
    for (uint k = 0u; k < 4u; k++) {
        g_quats.v[4u * i + k] = g_q[k];
    }
}
