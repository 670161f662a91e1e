// Storage and accumulation type of identity features: f16 with FEAT_F16 (devices with
// shaderFloat16 and 16-bit storage), f32 otherwise.
#ifdef FEAT_F16
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#define FEAT_T float16_t
#else
#define FEAT_T float
#endif

// Floats per pixel of a ∂L/∂F image: D rounded up to even, so channel pairs lie on 8-byte
// boundaries (the host's `raster::feature_grad_stride`).
uint feature_grad_stride(uint d) {
    return d + (d & 1u);
}
