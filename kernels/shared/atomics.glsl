// Global f32 atomic add: native (GL_EXT_shader_atomic_float) or, with ATOMIC_CAS defined,
// a compare-and-swap loop on the bits for devices without shaderBufferFloat32AtomicAdd.
// GRAD_T is the element type of the buffers the adds target.
#ifndef ATOMIC_CAS
#extension GL_EXT_shader_atomic_float : require
#define GRAD_T float
#define ATOMIC_ADD(buf, i, val) atomicAdd(buf.v[i], (val))
#else
#define GRAD_T uint
#define ATOMIC_ADD(buf, i, val)                                                          \
    {                                                                                    \
        uint old_ = buf.v[i];                                                            \
        for (;;) {                                                                       \
            uint prev_ = atomicCompSwap(buf.v[i], old_, floatBitsToUint(uintBitsToFloat(old_) + (val))); \
            if (prev_ == old_) break;                                                    \
            old_ = prev_;                                                                \
        }                                                                                \
    }
#endif
