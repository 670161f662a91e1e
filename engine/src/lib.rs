//! sago's Vulkan compute engine: device, memory, recordings, reflected kernels, and the
//! GPU primitives built on them, each with a CPU reference in [`reference`].

pub mod densify;
pub mod error;
pub mod fitter;
pub mod gold;
pub mod kernel;
pub mod loss;
pub mod metrics;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod perf;
pub mod raster;
pub mod recording;
pub mod reference;
pub mod reg3d;
mod vk;

pub use error::{Error, Result};
pub use perf::PerfCounters;
pub use recording::{grid, Dispatch, ReadBack, Recording};
pub use vk::{
    flag_value, list_devices, process_env, tuning_var, Buffer, BufferSlice, Context, DeviceInfo,
    MemoryLocation, Program, Tuning, VarLookup,
};

/// Every compiled kernel, generated at build time from `kernels/*.comp`.
pub mod kernels {
    include!(concat!(env!("OUT_DIR"), "/kernels.rs"));
}

/// Serialises an f32 as the shortest decimal that reads back to it (0.8, not
/// 0.800000011920929), for configuration files people read.
pub fn serde_f32_short<S: serde::Serializer>(
    v: &f32,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_f64(v.to_string().parse::<f64>().unwrap_or(*v as f64))
}
