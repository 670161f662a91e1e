//! The only module that touches Vulkan. Everything above it records work
//! ([`crate::Recording`]) and never sees a raw handle.
//!
//! - `mod.rs`: instance, device selection, features, validation messenger, teardown.
//! - `memory.rs`: named buffers on gpu-allocator, live-allocation registry.
//! - `pipeline.rs`: pipelines built from reflected kernels, cached by specialization.
//! - `program.rs`: a recording turned into a command buffer with derived barriers and
//!   timestamp queries; submission, fences, read-back, perf counters.

mod memory;
mod pipeline;
mod program;

pub use memory::{Buffer, BufferSlice, MemoryLocation};
pub use program::{Program, TEXEL_BYTES};

use std::collections::{BTreeMap, HashMap};
use std::ffi::{c_void, CStr};
use std::mem::ManuallyDrop;
use std::sync::{Arc, Mutex};

use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};

use crate::error::{Error, Result, VkResultExt};
use crate::perf::PerfCounters;

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";

/// What the rest of sago may know about the device: the limits that shape kernels.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DeviceInfo {
    pub index: usize,
    pub name: String,
    pub kind: String,
    pub api_version: String,
    pub driver: String,
    /// VkPhysicalDeviceProperties::driverVersion, in the vendor's packing.
    pub driver_version: u32,
    pub subgroup_size: u32,
    pub min_subgroup_size: u32,
    pub max_subgroup_size: u32,
    pub subgroup_size_control: bool,
    /// Subgroup shuffles in compute shaders (the raster backward's broadcast walk sums
    /// with them).
    pub subgroup_shuffle: bool,
    pub full_subgroups: bool,
    pub max_shared_memory: u32,
    pub max_workgroup_invocations: u32,
    pub max_workgroup_count: [u32; 3],
    pub max_storage_buffer_range: u64,
    pub max_allocation_size: u64,
    pub min_storage_offset_alignment: u64,
    /// maxTexelBufferElements: the texels one uniform texel buffer view may span.
    pub max_texel_buffer_elements: u64,
    pub min_texel_offset_alignment: u64,
    pub max_push_constants: u32,
    pub shader_float16: bool,
    pub storage_16bit: bool,
    pub shader_int64: bool,
    pub buffer_float32_atomic_add: bool,
    pub shared_float32_atomic_add: bool,
    pub buffer_device_address: bool,
    pub timestamps: bool,
    pub timestamp_period_ns: f32,
}

impl DeviceInfo {
    pub fn is_cpu(&self) -> bool {
        self.kind == "cpu"
    }
}

/// Messages from VK_LAYER_KHRONOS_validation, collected by the debug messenger.
#[derive(Default)]
pub(crate) struct ValidationLog {
    errors: Mutex<Vec<String>>,
}

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    let msg = if data.is_null() || (*data).p_message.is_null() {
        String::from("(no message)")
    } else {
        CStr::from_ptr((*data).p_message)
            .to_string_lossy()
            .into_owned()
    };
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        let log = &*(user as *const ValidationLog);
        if let Ok(mut e) = log.errors.lock() {
            e.push(msg);
        }
    } else {
        eprintln!("[vulkan] {msg}");
    }
    vk::FALSE
}

pub(crate) struct Shared {
    _entry: ash::Entry,
    instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    validation: Box<ValidationLog>,
    pub(crate) device: ash::Device,
    pub(crate) queue: Mutex<vk::Queue>,
    pub(crate) command_pool: Mutex<vk::CommandPool>,
    pub(crate) allocator: ManuallyDrop<Mutex<Allocator>>,
    pub(crate) info: DeviceInfo,
    pub(crate) timestamp_mask: u64,
    pub(crate) pipelines: Mutex<HashMap<pipeline::Key, pipeline::Pipeline>>,
    /// Live buffers: id → (name, bytes).
    pub(crate) live: Mutex<BTreeMap<u64, (String, u64)>>,
    pub(crate) next_id: std::sync::atomic::AtomicU64,
    pub(crate) perf: Mutex<PerfCounters>,
    pub(crate) tuning: Tuning,
}

impl Shared {
    pub(crate) fn take_validation_errors(&self) -> Vec<String> {
        self.validation
            .errors
            .lock()
            .map(|mut e| std::mem::take(&mut *e))
            .unwrap_or_default()
    }
}

impl Drop for Shared {
    fn drop(&mut self) {
        unsafe {
            let _ = self.device.device_wait_idle();
            if let Ok(mut p) = self.pipelines.lock() {
                for (_, pl) in p.drain() {
                    pl.destroy(&self.device);
                }
            }
            if let Ok(pool) = self.command_pool.lock() {
                self.device.destroy_command_pool(*pool, None);
            }
            ManuallyDrop::drop(&mut self.allocator);
            self.device.destroy_device(None);
            if let Some((d, m)) = self.debug.take() {
                d.destroy_debug_utils_messenger(m, None);
            }
            self.instance.destroy_instance(None);
        }
    }
}

/// A Vulkan device with one compute queue. Cheap to clone; buffers and programs keep the
/// device alive. Call [`Context::close`] at the end to check for leaks and validation errors.
#[derive(Clone)]
pub struct Context {
    pub(crate) shared: Arc<Shared>,
}

/// A lookup of environment variables (the process's, or a test's own).
pub type VarLookup<'a> =
    &'a dyn Fn(&'static str) -> std::result::Result<String, std::env::VarError>;

/// Reads the tuning variable `name` through `var` and parses it with `f`: `None` when
/// unset, and a value `f` refuses is an error naming the variable, the value and what was
/// `expected` (so a benchmark never silently runs the default it was meant to change).
/// Each stage owns and checks its own variables (the rasterizer's, the GEMM's); the
/// context reads only its own.
pub fn tuning_var<T>(
    var: VarLookup,
    name: &'static str,
    expected: &'static str,
    f: &dyn Fn(&str) -> Option<T>,
) -> Result<Option<T>> {
    let bad = |value: String| Error::BadEnv {
        name,
        value,
        expected,
    };
    match var(name) {
        Ok(v) => f(&v).map(Some).ok_or_else(|| bad(v)),
        Err(std::env::VarError::NotUnicode(v)) => Err(bad(v.to_string_lossy().into())),
        Err(std::env::VarError::NotPresent) => Ok(None),
    }
}

/// `0` or `1` as a flag.
pub fn flag_value(v: &str) -> Option<bool> {
    match v {
        "0" => Some(false),
        "1" => Some(true),
        _ => None,
    }
}

/// The process environment as a [`VarLookup`].
pub fn process_env(name: &'static str) -> std::result::Result<String, std::env::VarError> {
    std::env::var(name)
}

/// The context's own settings, read when it opens.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Tuning {
    /// `SAGO_VALIDATE=1`: the Khronos validation layer on ("" and 0: off).
    pub validate: bool,
}

impl Tuning {
    /// From the process environment.
    pub fn from_env() -> Result<Tuning> {
        Self::from_vars(&process_env)
    }

    /// From any variable lookup (the tests give their own).
    pub fn from_vars(var: VarLookup) -> Result<Tuning> {
        let validate = tuning_var(var, "SAGO_VALIDATE", "0 or 1", &|v| match v {
            "" | "0" => Some(false),
            "1" => Some(true),
            _ => None,
        })?;
        Ok(Tuning {
            validate: validate.unwrap_or(false),
        })
    }
}

fn version_string(v: u32) -> String {
    format!(
        "{}.{}.{}",
        vk::api_version_major(v),
        vk::api_version_minor(v),
        vk::api_version_patch(v)
    )
}

fn kind_name(t: vk::PhysicalDeviceType) -> &'static str {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => "discrete",
        vk::PhysicalDeviceType::INTEGRATED_GPU => "integrated",
        vk::PhysicalDeviceType::VIRTUAL_GPU => "virtual",
        vk::PhysicalDeviceType::CPU => "cpu",
        _ => "other",
    }
}

fn kind_rank(t: vk::PhysicalDeviceType) -> u32 {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => 0,
        vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
        vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
        vk::PhysicalDeviceType::CPU => 3,
        _ => 4,
    }
}

/// What the default choice of a device reads.
struct DeviceKey {
    rank: u32,
    api: u32,
    driver_version: u32,
    index: usize,
    name: String,
}

/// The default device among usable ones: the best kind (`kind_rank`), and of two drivers
/// for one device (a system lavapipe and the newer one `.ci/deps` registers beside it) the
/// newer, by API version and then driver version (lavapipe reports driverVersion 1 in
/// every release); otherwise the first listed. Returns its position in `keys`.
fn pick_device(keys: &[DeviceKey]) -> Option<usize> {
    let newest = |k: &DeviceKey| {
        !keys.iter().any(|o| {
            o.rank == k.rank
                && o.name == k.name
                && (o.api, o.driver_version, std::cmp::Reverse(o.index))
                    > (k.api, k.driver_version, std::cmp::Reverse(k.index))
        })
    };
    (0..keys.len())
        .filter(|&i| newest(&keys[i]))
        .min_by_key(|&i| (keys[i].rank, keys[i].index))
}

struct Candidate {
    pd: vk::PhysicalDevice,
    info: DeviceInfo,
    queue_family: u32,
    rank: u32,
    /// The raw API version: lavapipe reports driverVersion 1 in every release, and its
    /// API version rises with them.
    api: u32,
    features_ok: Result<(), String>,
}

unsafe fn has_ext(instance: &ash::Instance, pd: vk::PhysicalDevice, name: &CStr) -> bool {
    instance
        .enumerate_device_extension_properties(pd)
        .map(|exts| exts.iter().any(|e| e.extension_name_as_c_str() == Ok(name)))
        .unwrap_or(false)
}

unsafe fn describe(
    instance: &ash::Instance,
    pd: vk::PhysicalDevice,
    index: usize,
) -> Option<Candidate> {
    let props = instance.get_physical_device_properties(pd);
    let name = props
        .device_name_as_c_str()
        .ok()?
        .to_string_lossy()
        .into_owned();
    let api = props.api_version;
    let families = instance.get_physical_device_queue_family_properties(pd);
    // Prefer a compute queue without graphics (async compute), else any compute queue.
    let qf = families
        .iter()
        .enumerate()
        .filter(|(_, f)| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
        .min_by_key(|(_, f)| f.queue_flags.contains(vk::QueueFlags::GRAPHICS) as u32)?;
    let timestamp_bits = qf.1.timestamp_valid_bits;
    let queue_family = qf.0 as u32;

    let mut subgroup = vk::PhysicalDeviceSubgroupProperties::default();
    let mut size_ctl = vk::PhysicalDeviceSubgroupSizeControlProperties::default();
    let mut driver = vk::PhysicalDeviceDriverProperties::default();
    let is13 = vk::api_version_minor(api) >= 3 || vk::api_version_major(api) > 1;
    let mut props2 = vk::PhysicalDeviceProperties2::default()
        .push_next(&mut subgroup)
        .push_next(&mut driver);
    if is13 {
        props2 = props2.push_next(&mut size_ctl);
    }
    instance.get_physical_device_properties2(pd, &mut props2);

    let mut f11 = vk::PhysicalDeviceVulkan11Features::default();
    let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
    let mut f13 = vk::PhysicalDeviceVulkan13Features::default();
    let mut fatomic = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
    let has_atomic = has_ext(instance, pd, ash::ext::shader_atomic_float::NAME);
    let mut f2 = vk::PhysicalDeviceFeatures2::default()
        .push_next(&mut f11)
        .push_next(&mut f12);
    if is13 {
        f2 = f2.push_next(&mut f13);
    }
    if has_atomic {
        f2 = f2.push_next(&mut fatomic);
    }
    instance.get_physical_device_features2(pd, &mut f2);
    let base = f2.features;

    let limits = props.limits;
    let stages_ok = subgroup
        .supported_stages
        .contains(vk::ShaderStageFlags::COMPUTE);
    let ops_ok = subgroup.supported_operations.contains(
        vk::SubgroupFeatureFlags::BASIC
            | vk::SubgroupFeatureFlags::VOTE
            | vk::SubgroupFeatureFlags::BALLOT
            | vk::SubgroupFeatureFlags::ARITHMETIC,
    );
    let features_ok = if api < vk::API_VERSION_1_2 {
        Err(format!("Vulkan {} < 1.2", version_string(api)))
    } else if !stages_ok || !ops_ok {
        Err("subgroup basic/vote/ballot/arithmetic operations in compute shaders".into())
    } else {
        Ok(())
    };
    let size_control = is13 && f13.subgroup_size_control == vk::TRUE;
    let info = DeviceInfo {
        index,
        name,
        kind: kind_name(props.device_type).into(),
        api_version: version_string(api),
        driver: format!(
            "{} {}",
            driver
                .driver_name_as_c_str()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            driver
                .driver_info_as_c_str()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        )
        .trim()
        .to_string(),
        driver_version: props.driver_version,
        subgroup_size: subgroup.subgroup_size,
        min_subgroup_size: if size_control {
            size_ctl.min_subgroup_size
        } else {
            subgroup.subgroup_size
        },
        max_subgroup_size: if size_control {
            size_ctl.max_subgroup_size
        } else {
            subgroup.subgroup_size
        },
        subgroup_size_control: size_control,
        subgroup_shuffle: stages_ok
            && subgroup
                .supported_operations
                .contains(vk::SubgroupFeatureFlags::SHUFFLE),
        full_subgroups: is13 && f13.compute_full_subgroups == vk::TRUE,
        max_shared_memory: limits.max_compute_shared_memory_size,
        max_workgroup_invocations: limits.max_compute_work_group_invocations,
        max_workgroup_count: limits.max_compute_work_group_count,
        max_storage_buffer_range: limits.max_storage_buffer_range as u64,
        max_allocation_size: {
            let mut m3 = vk::PhysicalDeviceMaintenance3Properties::default();
            let mut p = vk::PhysicalDeviceProperties2::default().push_next(&mut m3);
            instance.get_physical_device_properties2(pd, &mut p);
            m3.max_memory_allocation_size
        },
        min_storage_offset_alignment: limits.min_storage_buffer_offset_alignment,
        max_texel_buffer_elements: limits.max_texel_buffer_elements as u64,
        min_texel_offset_alignment: limits.min_texel_buffer_offset_alignment,
        max_push_constants: limits.max_push_constants_size,
        shader_float16: f12.shader_float16 == vk::TRUE,
        storage_16bit: f11.storage_buffer16_bit_access == vk::TRUE,
        shader_int64: base.shader_int64 == vk::TRUE,
        buffer_float32_atomic_add: has_atomic
            && fatomic.shader_buffer_float32_atomic_add == vk::TRUE,
        shared_float32_atomic_add: has_atomic
            && fatomic.shader_shared_float32_atomic_add == vk::TRUE,
        buffer_device_address: f12.buffer_device_address == vk::TRUE,
        timestamps: timestamp_bits > 0 && limits.timestamp_period > 0.0,
        timestamp_period_ns: limits.timestamp_period,
    };
    Some(Candidate {
        pd,
        rank: kind_rank(props.device_type),
        api,
        info,
        queue_family,
        features_ok,
    })
}

struct Instance {
    entry: ash::Entry,
    instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    validation: Box<ValidationLog>,
}

impl Instance {
    unsafe fn new(validate: bool) -> Result<Self> {
        let entry = ash::Entry::load().map_err(|e| Error::NoLoader(e.to_string()))?;
        let mut layers = vec![];
        let mut exts = vec![];
        if validate {
            let available = entry
                .enumerate_instance_layer_properties()
                .vk("vkEnumerateInstanceLayerProperties")?;
            if !available
                .iter()
                .any(|l| l.layer_name_as_c_str() == Ok(VALIDATION_LAYER))
            {
                return Err(Error::NoValidationLayer);
            }
            layers.push(VALIDATION_LAYER.as_ptr());
            exts.push(ash::ext::debug_utils::NAME.as_ptr());
        }
        let app = vk::ApplicationInfo::default()
            .application_name(c"sago")
            .engine_name(c"sago-engine")
            .api_version(vk::API_VERSION_1_3);
        let info = vk::InstanceCreateInfo::default()
            .application_info(&app)
            .enabled_layer_names(&layers)
            .enabled_extension_names(&exts);
        let instance = entry.create_instance(&info, None).vk("vkCreateInstance")?;
        let validation = Box::<ValidationLog>::default();
        let debug = if validate {
            let d = ash::ext::debug_utils::Instance::new(&entry, &instance);
            let ci = vk::DebugUtilsMessengerCreateInfoEXT::default()
                .message_severity(
                    vk::DebugUtilsMessageSeverityFlagsEXT::ERROR
                        | vk::DebugUtilsMessageSeverityFlagsEXT::WARNING,
                )
                .message_type(
                    vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                        | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                        | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
                )
                .pfn_user_callback(Some(debug_callback))
                .user_data(&*validation as *const ValidationLog as *mut c_void);
            let m = d
                .create_debug_utils_messenger(&ci, None)
                .vk("vkCreateDebugUtilsMessengerEXT")?;
            Some((d, m))
        } else {
            None
        };
        Ok(Self {
            entry,
            instance,
            debug,
            validation,
        })
    }

    unsafe fn candidates(&self) -> Result<Vec<Candidate>> {
        let pds = self
            .instance
            .enumerate_physical_devices()
            .vk("vkEnumeratePhysicalDevices")?;
        Ok(pds
            .into_iter()
            .enumerate()
            .filter_map(|(i, pd)| describe(&self.instance, pd, i))
            .collect())
    }

    unsafe fn destroy(self) {
        if let Some((d, m)) = self.debug {
            d.destroy_debug_utils_messenger(m, None);
        }
        self.instance.destroy_instance(None);
    }
}

/// Lists every Vulkan device with the limits that matter, usable or not.
pub fn list_devices() -> Result<Vec<(DeviceInfo, Result<(), String>)>> {
    unsafe {
        let inst = Instance::new(false)?;
        let c = inst.candidates();
        let out = c.map(|c| c.into_iter().map(|c| (c.info, c.features_ok)).collect());
        inst.destroy();
        out
    }
}

impl Context {
    /// Opens the best device: discrete > integrated > virtual > CPU, or the one named by
    /// `SAGO_DEVICE` (an index from `sago-bench devices` or a case-insensitive name
    /// substring). `SAGO_VALIDATE=1` turns on the Khronos validation layer; its errors
    /// make [`Context::run`] and [`Context::close`] fail.
    pub fn new() -> Result<Self> {
        Self::with_options(
            std::env::var("SAGO_DEVICE").ok().as_deref(),
            Tuning::from_env()?.validate,
        )
    }

    pub fn with_options(device: Option<&str>, validate: bool) -> Result<Self> {
        let tuning = Tuning::from_env()?;
        unsafe {
            let inst = Instance::new(validate)?;
            match Self::open(&inst, device) {
                Ok((pd, info, qf)) => Self::create(inst, pd, info, qf, tuning),
                Err(e) => {
                    inst.destroy();
                    Err(e)
                }
            }
        }
    }

    unsafe fn open(
        inst: &Instance,
        wanted: Option<&str>,
    ) -> Result<(vk::PhysicalDevice, DeviceInfo, u32)> {
        let mut c = inst.candidates()?;
        let available = c
            .iter()
            .map(|c| format!("[{}] {} ({})", c.info.index, c.info.name, c.info.kind))
            .collect::<Vec<_>>()
            .join(", ");
        if let Some(w) = wanted.filter(|w| !w.trim().is_empty()) {
            let w = w.trim();
            let lw = w.to_lowercase();
            let chosen = match w.parse::<usize>() {
                Ok(i) => c.into_iter().find(|c| c.info.index == i),
                Err(_) => c
                    .into_iter()
                    .find(|c| c.info.name.to_lowercase().contains(&lw)),
            };
            let chosen = chosen.ok_or_else(|| Error::DeviceNotFound {
                wanted: w.to_string(),
                available: if available.is_empty() {
                    "none".into()
                } else {
                    available.clone()
                },
            })?;
            if let Err(why) = &chosen.features_ok {
                return Err(Error::NoDevice(format!(
                    ": {} lacks {why}",
                    chosen.info.name
                )));
            }
            return Ok((chosen.pd, chosen.info, chosen.queue_family));
        }
        let reasons: Vec<String> = c
            .iter()
            .filter_map(|c| {
                c.features_ok
                    .as_ref()
                    .err()
                    .map(|e| format!("{} lacks {e}", c.info.name))
            })
            .collect();
        c.retain(|c| c.features_ok.is_ok());
        let keys: Vec<DeviceKey> = c
            .iter()
            .map(|c| DeviceKey {
                rank: c.rank,
                api: c.api,
                driver_version: c.info.driver_version,
                index: c.info.index,
                name: c.info.name.clone(),
            })
            .collect();
        match pick_device(&keys).map(|i| c.swap_remove(i)) {
            Some(best) => Ok((best.pd, best.info, best.queue_family)),
            None => Err(Error::NoDevice(if reasons.is_empty() {
                String::new()
            } else {
                format!(" ({})", reasons.join("; "))
            })),
        }
    }

    unsafe fn create(
        inst: Instance,
        pd: vk::PhysicalDevice,
        info: DeviceInfo,
        qf: u32,
        tuning: Tuning,
    ) -> Result<Self> {
        let instance = &inst.instance;
        let prio = [1.0f32];
        let queues = [vk::DeviceQueueCreateInfo::default()
            .queue_family_index(qf)
            .queue_priorities(&prio)];
        let mut exts = vec![];
        let has_atomic = info.buffer_float32_atomic_add || info.shared_float32_atomic_add;
        if has_atomic {
            exts.push(ash::ext::shader_atomic_float::NAME.as_ptr());
        }
        let base = vk::PhysicalDeviceFeatures::default().shader_int64(info.shader_int64);
        let mut f11 = vk::PhysicalDeviceVulkan11Features::default()
            .storage_buffer16_bit_access(info.storage_16bit);
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default()
            .shader_float16(info.shader_float16)
            .host_query_reset(false);
        let mut f13 = vk::PhysicalDeviceVulkan13Features::default()
            .subgroup_size_control(info.subgroup_size_control)
            .compute_full_subgroups(info.full_subgroups);
        let mut fatomic = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default()
            .shader_buffer_float32_atomic_add(info.buffer_float32_atomic_add)
            .shader_shared_float32_atomic_add(info.shared_float32_atomic_add);
        let mut f2 = vk::PhysicalDeviceFeatures2::default()
            .features(base)
            .push_next(&mut f11)
            .push_next(&mut f12);
        if info.subgroup_size_control || info.full_subgroups {
            f2 = f2.push_next(&mut f13);
        }
        if has_atomic {
            f2 = f2.push_next(&mut fatomic);
        }
        let ci = vk::DeviceCreateInfo::default()
            .queue_create_infos(&queues)
            .enabled_extension_names(&exts)
            .push_next(&mut f2);
        let device = match instance.create_device(pd, &ci, None) {
            Ok(d) => d,
            Err(e) => {
                inst.destroy();
                return Err(Error::Vk {
                    call: "vkCreateDevice",
                    result: e,
                });
            }
        };
        let queue = device.get_device_queue(qf, 0);
        let pool_ci = vk::CommandPoolCreateInfo::default()
            .queue_family_index(qf)
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER);
        let pool = device
            .create_command_pool(&pool_ci, None)
            .vk("vkCreateCommandPool")?;
        let allocator = Allocator::new(&AllocatorCreateDesc {
            instance: instance.clone(),
            device: device.clone(),
            physical_device: pd,
            debug_settings: Default::default(),
            buffer_device_address: false,
            allocation_sizes: Default::default(),
        })
        .map_err(|e| Error::Alloc {
            name: "allocator".into(),
            size: 0,
            in_use: 0,
            count: 0,
            source: e,
        })?;
        let families = instance.get_physical_device_queue_family_properties(pd);
        let bits = families[qf as usize].timestamp_valid_bits;
        let timestamp_mask = if bits >= 64 {
            u64::MAX
        } else {
            (1u64 << bits) - 1
        };
        let Instance {
            entry,
            instance,
            debug,
            validation,
        } = inst;
        Ok(Context {
            shared: Arc::new(Shared {
                _entry: entry,
                instance,
                debug,
                validation,
                device,
                queue: Mutex::new(queue),
                command_pool: Mutex::new(pool),
                allocator: ManuallyDrop::new(Mutex::new(allocator)),
                info,
                timestamp_mask,
                pipelines: Mutex::new(HashMap::new()),
                live: Mutex::new(BTreeMap::new()),
                next_id: std::sync::atomic::AtomicU64::new(1),
                perf: Mutex::new(PerfCounters::default()),
                tuning,
            }),
        })
    }

    pub fn info(&self) -> &DeviceInfo {
        &self.shared.info
    }

    /// The tuning variables as parsed when the context opened.
    pub fn tuning(&self) -> &Tuning {
        &self.shared.tuning
    }

    /// Whether the validation layer is on for this context.
    pub fn validating(&self) -> bool {
        self.shared.debug.is_some()
    }

    /// Fails with every validation error reported since the last check.
    pub fn check_validation(&self) -> Result<()> {
        let errors = self.shared.take_validation_errors();
        if errors.is_empty() {
            Ok(())
        } else {
            Err(Error::Validation {
                count: errors.len(),
                messages: errors.join("\n"),
            })
        }
    }

    /// Names of the buffers alive now.
    pub fn live_buffers(&self) -> Vec<String> {
        self.shared
            .live
            .lock()
            .map(|l| l.values().map(|v| v.0.clone()).collect())
            .unwrap_or_default()
    }

    /// Bytes held by live buffers, and their count.
    pub fn live_bytes(&self) -> (u64, usize) {
        self.shared
            .live
            .lock()
            .map(|l| (l.values().map(|v| v.1).sum(), l.len()))
            .unwrap_or_default()
    }

    /// Timing of every labelled dispatch run so far on this context.
    pub fn perf(&self) -> PerfCounters {
        self.shared
            .perf
            .lock()
            .map(|p| p.clone())
            .unwrap_or_default()
    }

    pub fn reset_perf(&self) {
        if let Ok(mut p) = self.shared.perf.lock() {
            *p = PerfCounters::default();
        }
    }

    /// Ends the session: fails if any buffer is still alive (a leak) or the validation
    /// layer reported an error. The device itself goes when the last handle drops.
    pub fn close(self) -> Result<()> {
        unsafe {
            let _ = self.shared.device.device_wait_idle();
        }
        self.check_validation()?;
        let live = self.live_buffers();
        if !live.is_empty() {
            return Err(Error::Leak {
                count: live.len(),
                names: live.join(", "),
            });
        }
        Ok(())
    }
}

/// Test helpers for the stages' tuning parsers.
#[cfg(test)]
pub(crate) mod tuning_tests {
    use super::{Error, VarLookup};
    use std::env::VarError;

    /// Parses with only `name` set to `value`.
    pub fn with<T>(
        parse: &dyn Fn(VarLookup) -> crate::Result<T>,
        name: &'static str,
        value: &str,
    ) -> crate::Result<T> {
        let value = value.to_string();
        parse(&move |n| {
            if n == name {
                Ok(value.clone())
            } else {
                Err(VarError::NotPresent)
            }
        })
    }

    /// Each (variable, a good value, a bad value): the good one parses, the bad one is
    /// refused by an error naming both.
    pub fn refusals<T: std::fmt::Debug>(
        parse: &dyn Fn(VarLookup) -> crate::Result<T>,
        cases: &[(&'static str, &str, &str)],
    ) {
        for &(name, good, bad) in cases {
            with(parse, name, good).unwrap_or_else(|e| panic!("{name}={good}: {e}"));
            match with(parse, name, bad) {
                Err(e @ Error::BadEnv { .. }) => {
                    let m = e.to_string();
                    assert!(m.contains(name) && m.contains(bad), "{m}");
                }
                other => panic!("{name}={bad} accepted: {other:?}"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::tuning_tests::{refusals, with};
    use super::{pick_device, DeviceKey, Tuning};
    use std::env::VarError;

    fn key(rank: u32, api: u32, index: usize, name: &str) -> DeviceKey {
        DeviceKey {
            rank,
            api,
            driver_version: 1,
            index,
            name: name.into(),
        }
    }

    #[test]
    fn the_newer_of_two_drivers_of_one_device_is_picked() {
        let (old, new) = (
            ash::vk::make_api_version(0, 1, 3, 230),
            ash::vk::make_api_version(0, 1, 4, 305),
        );
        let lvp = "llvmpipe (LLVM 15.0.6, 256 bits)";
        assert_eq!(
            pick_device(&[key(3, old, 0, lvp), key(3, new, 1, lvp)]),
            Some(1)
        );
        assert_eq!(
            pick_device(&[key(3, new, 0, lvp), key(3, old, 1, lvp)]),
            Some(0)
        );
        // Equal drivers: the first listed.
        assert_eq!(
            pick_device(&[key(3, old, 0, lvp), key(3, old, 1, lvp)]),
            Some(0)
        );
        // A GPU before any CPU, whatever the versions; distinct devices in listed order.
        assert_eq!(
            pick_device(&[key(3, new, 0, lvp), key(0, old, 1, "gpu")]),
            Some(1)
        );
        assert_eq!(
            pick_device(&[key(0, old, 0, "a"), key(0, new, 1, "b")]),
            Some(0)
        );
        assert_eq!(pick_device(&[]), None);
    }

    #[test]
    fn context_variables_are_refused_by_name() {
        assert_eq!(
            Tuning::from_vars(&|_| Err(VarError::NotPresent)).unwrap(),
            Tuning::default()
        );
        let t = |v| with(&Tuning::from_vars, "SAGO_VALIDATE", v).unwrap();
        assert!(t("1").validate);
        assert!(!t("0").validate && !t("").validate);
        refusals(&Tuning::from_vars, &[("SAGO_VALIDATE", "1", "true")]);
    }
}
