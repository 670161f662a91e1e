//! Typed errors of the engine. Each names the kernel, binding or allocation involved.

use ash::vk;

#[derive(thiserror::Error, Debug)]
pub enum Error {
    #[error(
        "no Vulkan loader could be loaded ({0}). Install the loader and a driver; on Debian/Ubuntu \
         without a GPU: `apt-get install -y libvulkan1 mesa-vulkan-drivers` (Mesa lavapipe, a CPU Vulkan device)"
    )]
    NoLoader(String),
    #[error(
        "no usable Vulkan device (need Vulkan 1.2 with a compute queue){0}. Without a GPU, install Mesa \
         lavapipe: `apt-get install -y mesa-vulkan-drivers`"
    )]
    NoDevice(String),
    #[error("SAGO_DEVICE={wanted:?} matches no Vulkan device; available: {available}")]
    DeviceNotFound { wanted: String, available: String },
    #[error(
        "SAGO_VALIDATE=1 but VK_LAYER_KHRONOS_validation is not installed: `apt-get install -y vulkan-validationlayers`"
    )]
    NoValidationLayer,
    #[error("{call} failed: {result}")]
    Vk {
        call: &'static str,
        result: vk::Result,
    },
    #[error(
        "allocating buffer `{name}` ({size} bytes) with {in_use} bytes already held by {count} buffers: {source}"
    )]
    Alloc {
        name: String,
        size: u64,
        in_use: u64,
        count: usize,
        source: gpu_allocator::AllocationError,
    },
    #[error("kernel `{kernel}`: {msg}")]
    Kernel { kernel: &'static str, msg: String },
    #[error("Vulkan validation reported {count} error(s):\n{messages}")]
    Validation { count: usize, messages: String },
    #[error("{count} buffer(s) still alive at teardown: {names}")]
    Leak { count: usize, names: String },
    #[error("device lost while running a program with passes: {0}")]
    DeviceLost(String),
    #[error("timed out after {secs} s waiting for a program with passes: {passes}")]
    Timeout { secs: u64, passes: String },
    #[error("environment variable {name}={value:?}: expected {expected}")]
    BadEnv {
        name: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

pub(crate) trait VkResultExt<T> {
    fn vk(self, call: &'static str) -> Result<T>;
}

impl<T> VkResultExt<T> for std::result::Result<T, vk::Result> {
    fn vk(self, call: &'static str) -> Result<T> {
        self.map_err(|result| Error::Vk { call, result })
    }
}
