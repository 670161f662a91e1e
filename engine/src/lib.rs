//! sago's Vulkan compute engine: device, memory, recordings, reflected kernels, and the
//! GPU primitives built on them, each with a CPU reference in [`reference`].

pub mod error;
pub mod kernel;
pub mod loss;
pub mod metrics;
pub mod ops;
pub mod optim;
pub mod perf;
pub mod raster;
pub mod recording;
pub mod reference;
mod vk;

pub use error::{Error, Result};
pub use perf::PerfCounters;
pub use recording::{grid, Dispatch, ReadBack, Recording};
pub use vk::{list_devices, Buffer, BufferSlice, Context, DeviceInfo, MemoryLocation, Program};

/// Every compiled kernel, generated at build time from `kernels/*.comp`.
pub mod kernels {
    include!(concat!(env!("OUT_DIR"), "/kernels.rs"));
}
