// Gaussian maths shared by the projection and rasterization kernels (3DGS / gsplat
// conventions: OpenCV camera axes, pixel centres at (j + 0.5, i + 0.5), 16×16 tiles).

const uint TILE = 16u;
const float ALPHA_MAX = 0.99;          // alpha clamp
const float ALPHA_MIN = 1.0 / 255.0;   // contributions below are skipped
const float T_MIN = 1e-4;              // a pixel stops before transmittance falls below
const float EPS2D = 0.3;               // low-pass dilation of the 2D covariance, px²

// SH basis constants (degree 0..3), as in the original 3DGS.
const float SH_C0 = 0.28209479177387814;
const float SH_C1 = 0.4886025119029199;
const float SH_C2[5] = float[5](1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
                                -1.0925484305920792, 0.5462742152960396);
const float SH_C3[7] = float[7](-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
                                0.3731763325901154, -0.4570457994644658, 1.445305721320277,
                                -0.5900435899266435);

bool all_finite(vec3 v) {
    return !any(isnan(v)) && !any(isinf(v));
}

// Rotation matrix of a unit quaternion (w, x, y, z), columns as GLSL stores them.
mat3 quat_to_mat(vec4 q) {
    float w = q.x, x = q.y, y = q.z, z = q.w;
    return mat3(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y),
        2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x),
        2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y));
}

float sigmoid(float x) {
    return 1.0 / (1.0 + exp(-x));
}
