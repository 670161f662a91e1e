//! Turns a [`Recording`] into a [`Program`]: one command buffer with descriptor sets,
//! push constants, barriers derived from declared access, and a pair of timestamp queries
//! around every dispatch. A program can be run any number of times.
//!
//! Barriers: the builder tracks, per buffer, the accesses since the last barrier. A
//! command that reads something written since then, or writes something read or written
//! since then, gets one global memory barrier first (source: every pending stage; the
//! tracker is then cleared). Buffers are tracked whole, which is conservative for
//! disjoint slices of one buffer.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use ash::vk;

use super::memory::{Buffer, BufferSlice, MemoryLocation};
use super::pipeline::{self, resolve_spec, Key};
use super::{Context, Shared};
use crate::error::{Error, Result, VkResultExt};
use crate::recording::{Command, Groups, ReadBack, Recording};

/// Seconds [`Context::run`] waits for a program before reporting a hang.
const RUN_TIMEOUT_S: u64 = 600;

struct Use {
    id: u64,
    read: bool,
    write: bool,
    stage: vk::PipelineStageFlags,
    access: vk::AccessFlags,
}

#[derive(Default)]
struct Pending {
    write_stage: vk::PipelineStageFlags,
    write_access: vk::AccessFlags,
    read_stage: vk::PipelineStageFlags,
}

#[derive(Default)]
struct Tracker {
    pending: HashMap<u64, Pending>,
}

impl Tracker {
    /// The barrier needed before `uses`, if any; then records `uses` as pending.
    fn before(
        &mut self,
        uses: &[Use],
    ) -> Option<(
        vk::PipelineStageFlags,
        vk::PipelineStageFlags,
        vk::MemoryBarrier<'static>,
    )> {
        let hazard = uses.iter().any(|u| {
            self.pending.get(&u.id).is_some_and(|p| {
                (u.read && !p.write_stage.is_empty())
                    || (u.write && (!p.write_stage.is_empty() || !p.read_stage.is_empty()))
            })
        });
        let mut out = None;
        if hazard {
            let mut src = vk::PipelineStageFlags::empty();
            let mut src_access = vk::AccessFlags::empty();
            for p in self.pending.values() {
                src |= p.write_stage | p.read_stage;
                src_access |= p.write_access;
            }
            let mut dst = vk::PipelineStageFlags::empty();
            let mut dst_access = vk::AccessFlags::empty();
            for u in uses {
                dst |= u.stage;
                dst_access |= u.access;
            }
            self.pending.clear();
            out = Some((
                src,
                dst,
                vk::MemoryBarrier::default()
                    .src_access_mask(src_access)
                    .dst_access_mask(dst_access),
            ));
        }
        for u in uses {
            let p = self.pending.entry(u.id).or_default();
            if u.write {
                p.write_stage |= u.stage;
                p.write_access |= u.access;
            }
            if u.read {
                p.read_stage |= u.stage;
            }
        }
        out
    }
}

fn transfer(id: u64, write: bool) -> Use {
    Use {
        id,
        read: !write,
        write,
        stage: vk::PipelineStageFlags::TRANSFER,
        access: if write {
            vk::AccessFlags::TRANSFER_WRITE
        } else {
            vk::AccessFlags::TRANSFER_READ
        },
    }
}

/// A built recording, ready to run. Holds every buffer it uses.
pub struct Program {
    shared: Arc<Shared>,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    desc_pool: vk::DescriptorPool,
    query_pool: vk::QueryPool,
    labels: Vec<(String, u64)>,
    readbacks: Vec<(Buffer, u64)>,
    _keep: Vec<Buffer>,
    /// Views of the uniform texel buffers the dispatches bind, one per (buffer, range).
    views: HashMap<(u64, u64, u64), vk::BufferView>,
    last_ns: Mutex<Vec<f64>>,
}

/// Bytes of one texel of a texel buffer: every one is viewed as RGBA32F, four floats
/// per texelFetch or image load and store (nn_gemm.comp's `direct_texels`).
pub const TEXEL_BYTES: u64 = 16;

/// Whether a reflected descriptor type is a (uniform or storage) texel buffer.
fn is_texel(ty: u32) -> bool {
    let ty = vk::DescriptorType::from_raw(ty as i32);
    ty == vk::DescriptorType::UNIFORM_TEXEL_BUFFER || ty == vk::DescriptorType::STORAGE_TEXEL_BUFFER
}

impl Program {
    /// The RGBA32F view of a slice's whole texels, made once per program.
    unsafe fn texel_view(&mut self, slice: &BufferSlice) -> Result<vk::BufferView> {
        let range = slice.size / TEXEL_BYTES * TEXEL_BYTES;
        let key = (slice.buffer.id(), slice.offset, range);
        if let Some(v) = self.views.get(&key) {
            return Ok(*v);
        }
        let v = self
            .shared
            .device
            .create_buffer_view(
                &vk::BufferViewCreateInfo::default()
                    .buffer(slice.buffer.inner.raw)
                    .format(vk::Format::R32G32B32A32_SFLOAT)
                    .offset(slice.offset)
                    .range(range),
                None,
            )
            .vk("vkCreateBufferView")?;
        self.views.insert(key, v);
        Ok(v)
    }

    /// Bytes of the distinct buffers the program binds or copies (its working memory).
    pub fn kept_bytes(&self) -> u64 {
        let mut seen = std::collections::HashSet::new();
        self._keep
            .iter()
            .filter(|b| seen.insert(std::sync::Arc::as_ptr(&b.inner)))
            .map(|b| b.allocated())
            .sum()
    }

    /// Bytes copied by read-back `rb` in the last run.
    pub fn read(&self, rb: ReadBack) -> Result<Vec<u8>> {
        let (buf, len) = self.readbacks.get(rb.0).ok_or_else(|| {
            Error::Invalid(format!("read-back {} is not part of this program", rb.0))
        })?;
        buf.read_mapped(0, *len)
    }

    /// [`Program::read`] as `T`s.
    pub fn read_vec<T: bytemuck::Pod>(&self, rb: ReadBack) -> Result<Vec<T>> {
        Ok(bytemuck::pod_collect_to_vec(&self.read(rb)?))
    }

    /// GPU nanoseconds of each dispatch in the last run, with its label.
    pub fn last_timings(&self) -> Vec<(String, f64)> {
        let ns = self.last_ns.lock().map(|v| v.clone()).unwrap_or_default();
        self.labels.iter().map(|l| l.0.clone()).zip(ns).collect()
    }

    /// Sum of the last run's dispatch times, in nanoseconds.
    pub fn last_gpu_ns(&self) -> f64 {
        self.last_ns.lock().map(|v| v.iter().sum()).unwrap_or(0.0)
    }

    fn pass_names(&self) -> String {
        let mut names: Vec<&str> = self.labels.iter().map(|l| l.0.as_str()).collect();
        names.dedup();
        names.join(", ")
    }
}

impl Drop for Program {
    fn drop(&mut self) {
        let d = &self.shared.device;
        unsafe {
            if d.get_fence_status(self.fence) == Ok(false) {
                let _ = d.device_wait_idle();
            }
            if let Ok(pool) = self.shared.command_pool.lock() {
                d.free_command_buffers(*pool, &[self.cmd]);
            }
            d.destroy_fence(self.fence, None);
            d.destroy_descriptor_pool(self.desc_pool, None);
            for v in self.views.values() {
                d.destroy_buffer_view(*v, None);
            }
            if self.query_pool != vk::QueryPool::null() {
                d.destroy_query_pool(self.query_pool, None);
            }
        }
    }
}

impl Context {
    /// Builds a recording into a program; checks every dispatch's bindings, push constants
    /// and sizes against the kernel's reflected layout and the device's limits.
    pub fn build(&self, rec: &Recording) -> Result<Program> {
        let sh = &self.shared;
        let info = &sh.info;
        let d = &sh.device;

        // Validate dispatches and resolve pipelines before touching Vulkan objects.
        let mut pipelines = vec![];
        let mut n_storage = 0u32;
        let mut n_uniform = 0u32;
        let mut n_texel = 0u32;
        let mut n_storage_texel = 0u32;
        for c in &rec.cmds {
            let Command::Dispatch(disp) = c else { continue };
            let k = disp.kernel;
            let kerr = |msg: String| Error::Kernel {
                kernel: k.name,
                msg,
            };
            let key = Key {
                name: k.name,
                spec: resolve_spec(k, &disp.spec)?,
                full_subgroups: disp.full_subgroups,
            };
            for (name, _) in &disp.bindings {
                if k.binding(name).is_none() {
                    let known: Vec<&str> = k.bindings.iter().map(|b| b.name).collect();
                    return Err(kerr(format!(
                        "no binding named `{name}` (bindings: {})",
                        known.join(", ")
                    )));
                }
            }
            for b in k.bindings {
                let given: Vec<_> = disp.bindings.iter().filter(|(n, _)| n == b.name).collect();
                let slice = match given.as_slice() {
                    [one] => &one.1,
                    [] => return Err(kerr(format!("binding `{}` was not bound", b.name))),
                    _ => {
                        return Err(kerr(format!(
                            "binding `{}` was bound more than once",
                            b.name
                        )))
                    }
                };
                if slice.size == 0 {
                    return Err(kerr(format!(
                        "binding `{}`: empty slice of `{}`",
                        b.name,
                        slice.buffer.name()
                    )));
                }
                let texels = is_texel(b.descriptor_type);
                if texels {
                    let n = slice.size / TEXEL_BYTES;
                    if n == 0 || n > info.max_texel_buffer_elements {
                        return Err(kerr(format!(
                            "binding `{}`: {} bytes of `{}` make {n} texels of {TEXEL_BYTES} bytes; \
                             a texel buffer holds 1 to the device's maxTexelBufferElements of {}",
                            b.name,
                            slice.size,
                            slice.buffer.name(),
                            info.max_texel_buffer_elements
                        )));
                    }
                    if slice.offset % info.min_texel_offset_alignment.max(1) != 0 {
                        return Err(kerr(format!(
                            "binding `{}`: offset {} is not a multiple of minTexelBufferOffsetAlignment {}",
                            b.name, slice.offset, info.min_texel_offset_alignment
                        )));
                    }
                } else if slice.size > info.max_storage_buffer_range {
                    return Err(kerr(format!(
                        "binding `{}`: {} bytes of `{}` exceed the device's maxStorageBufferRange of {} bytes \
                         (split the data into windows of at most that size)",
                        b.name,
                        slice.size,
                        slice.buffer.name(),
                        info.max_storage_buffer_range
                    )));
                }
                if !texels && slice.offset % info.min_storage_offset_alignment != 0 {
                    return Err(kerr(format!(
                        "binding `{}`: offset {} is not a multiple of minStorageBufferOffsetAlignment {}",
                        b.name, slice.offset, info.min_storage_offset_alignment
                    )));
                }
                match pipeline::descriptor_type(k, b.descriptor_type)? {
                    vk::DescriptorType::UNIFORM_BUFFER => n_uniform += 1,
                    vk::DescriptorType::UNIFORM_TEXEL_BUFFER => n_texel += 1,
                    vk::DescriptorType::STORAGE_TEXEL_BUFFER => n_storage_texel += 1,
                    _ => n_storage += 1,
                }
            }
            if disp.push.len() != k.push_constant_size as usize {
                return Err(kerr(format!(
                    "push constants are {} bytes, the kernel declares {}",
                    disp.push.len(),
                    k.push_constant_size
                )));
            }
            match &disp.groups {
                Groups::Direct(g) => {
                    for (a, (&n, &max)) in g.iter().zip(&info.max_workgroup_count).enumerate() {
                        if n > max {
                            return Err(kerr(format!(
                                "{n} workgroups along axis {a} exceed the device's {max}"
                            )));
                        }
                    }
                }
                Groups::Indirect(s) => {
                    if s.size < 12 || s.offset % 4 != 0 {
                        return Err(kerr(format!(
                            "indirect arguments need 12 bytes at a 4-byte aligned offset, got {} bytes at {}",
                            s.size, s.offset
                        )));
                    }
                }
            }
            pipelines.push(sh.pipeline(k, &key)?);
        }

        unsafe {
            let n_sets = pipelines.len().max(1) as u32;
            let mut sizes = vec![];
            if n_storage > 0 {
                sizes.push(vk::DescriptorPoolSize {
                    ty: vk::DescriptorType::STORAGE_BUFFER,
                    descriptor_count: n_storage,
                });
            }
            if n_uniform > 0 {
                sizes.push(vk::DescriptorPoolSize {
                    ty: vk::DescriptorType::UNIFORM_BUFFER,
                    descriptor_count: n_uniform,
                });
            }
            for (ty, n) in [
                (vk::DescriptorType::UNIFORM_TEXEL_BUFFER, n_texel),
                (vk::DescriptorType::STORAGE_TEXEL_BUFFER, n_storage_texel),
            ] {
                if n > 0 {
                    sizes.push(vk::DescriptorPoolSize {
                        ty,
                        descriptor_count: n,
                    });
                }
            }
            if sizes.is_empty() {
                sizes.push(vk::DescriptorPoolSize {
                    ty: vk::DescriptorType::STORAGE_BUFFER,
                    descriptor_count: 1,
                });
            }
            let desc_pool = d
                .create_descriptor_pool(
                    &vk::DescriptorPoolCreateInfo::default()
                        .max_sets(n_sets)
                        .pool_sizes(&sizes),
                    None,
                )
                .vk("vkCreateDescriptorPool")?;
            let fence = d
                .create_fence(&vk::FenceCreateInfo::default(), None)
                .vk("vkCreateFence");
            let fence = match fence {
                Ok(f) => f,
                Err(e) => {
                    d.destroy_descriptor_pool(desc_pool, None);
                    return Err(e);
                }
            };
            let cmd = {
                let pool = sh
                    .command_pool
                    .lock()
                    .map_err(|_| Error::Invalid("command pool lock poisoned".into()))?;
                d.allocate_command_buffers(
                    &vk::CommandBufferAllocateInfo::default()
                        .command_pool(*pool)
                        .level(vk::CommandBufferLevel::PRIMARY)
                        .command_buffer_count(1),
                )
            };
            let cmd = match cmd {
                Ok(c) => c[0],
                Err(e) => {
                    d.destroy_fence(fence, None);
                    d.destroy_descriptor_pool(desc_pool, None);
                    return Err(Error::Vk {
                        call: "vkAllocateCommandBuffers",
                        result: e,
                    });
                }
            };
            let query_pool = if info.timestamps && !pipelines.is_empty() {
                d.create_query_pool(
                    &vk::QueryPoolCreateInfo::default()
                        .query_type(vk::QueryType::TIMESTAMP)
                        .query_count(2 * pipelines.len() as u32),
                    None,
                )
                .unwrap_or(vk::QueryPool::null())
            } else {
                vk::QueryPool::null()
            };
            // From here on the program owns everything; errors drop it, which frees them.
            let mut prog = Program {
                shared: sh.clone(),
                cmd,
                fence,
                desc_pool,
                query_pool,
                labels: vec![],
                readbacks: vec![],
                _keep: vec![],
                views: HashMap::new(),
                last_ns: Mutex::new(vec![]),
            };
            self.record(rec, &pipelines, &mut prog)?;
            Ok(prog)
        }
    }

    unsafe fn record(
        &self,
        rec: &Recording,
        pipelines: &[pipeline::Pipeline],
        prog: &mut Program,
    ) -> Result<()> {
        let sh = &self.shared;
        let d = &sh.device;
        let cmd = prog.cmd;
        // Recording uses the command buffer's pool, which threads building programs at the
        // same time must not share unsynchronised.
        let _pool = sh
            .command_pool
            .lock()
            .map_err(|_| Error::Invalid("command pool lock poisoned".into()))?;
        d.begin_command_buffer(cmd, &vk::CommandBufferBeginInfo::default())
            .vk("vkBeginCommandBuffer")?;
        if prog.query_pool != vk::QueryPool::null() {
            d.cmd_reset_query_pool(cmd, prog.query_pool, 0, 2 * pipelines.len() as u32);
        }
        // Earlier submissions' writes become visible to this one.
        let all = vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
            .dst_access_mask(vk::AccessFlags::MEMORY_READ | vk::AccessFlags::MEMORY_WRITE);
        d.cmd_pipeline_barrier(
            cmd,
            vk::PipelineStageFlags::ALL_COMMANDS,
            vk::PipelineStageFlags::ALL_COMMANDS,
            vk::DependencyFlags::empty(),
            &[all],
            &[],
            &[],
        );
        let mut tracker = Tracker::default();
        let barrier = |tracker: &mut Tracker, uses: &[Use]| {
            if let Some((src, dst, mb)) = tracker.before(uses) {
                d.cmd_pipeline_barrier(
                    cmd,
                    src,
                    dst,
                    vk::DependencyFlags::empty(),
                    &[mb],
                    &[],
                    &[],
                );
            }
        };
        let mut next_pipeline = 0usize;
        let mut any_readback = false;
        for c in &rec.cmds {
            match c {
                Command::Write { dst, data } => {
                    let staging = self.buffer(
                        &format!("staging for {}", dst.buffer.name()),
                        data.len() as u64,
                        MemoryLocation::Upload,
                    )?;
                    staging.write_mapped(0, data)?;
                    barrier(&mut tracker, &[transfer(dst.buffer.id(), true)]);
                    let region = vk::BufferCopy {
                        src_offset: 0,
                        dst_offset: dst.offset,
                        size: data.len() as u64,
                    };
                    d.cmd_copy_buffer(cmd, staging.inner.raw, dst.buffer.inner.raw, &[region]);
                    prog._keep.push(staging);
                    prog._keep.push(dst.buffer.clone());
                }
                Command::Fill { dst, value } => {
                    if dst.offset % 4 != 0 || dst.size % 4 != 0 {
                        return Err(Error::Invalid(format!(
                            "fill of `{}` needs offset and size multiples of 4, got {} and {}",
                            dst.buffer.name(),
                            dst.offset,
                            dst.size
                        )));
                    }
                    barrier(&mut tracker, &[transfer(dst.buffer.id(), true)]);
                    d.cmd_fill_buffer(cmd, dst.buffer.inner.raw, dst.offset, dst.size, *value);
                    prog._keep.push(dst.buffer.clone());
                }
                Command::Copy { src, dst } => {
                    let size = src.size.min(dst.size);
                    barrier(
                        &mut tracker,
                        &[
                            transfer(src.buffer.id(), false),
                            transfer(dst.buffer.id(), true),
                        ],
                    );
                    let region = vk::BufferCopy {
                        src_offset: src.offset,
                        dst_offset: dst.offset,
                        size,
                    };
                    d.cmd_copy_buffer(cmd, src.buffer.inner.raw, dst.buffer.inner.raw, &[region]);
                    prog._keep.push(src.buffer.clone());
                    prog._keep.push(dst.buffer.clone());
                }
                Command::ReadBack { src } => {
                    let host = self.buffer(
                        &format!("read-back of {}", src.buffer.name()),
                        src.size,
                        MemoryLocation::Download,
                    )?;
                    barrier(&mut tracker, &[transfer(src.buffer.id(), false)]);
                    let region = vk::BufferCopy {
                        src_offset: src.offset,
                        dst_offset: 0,
                        size: src.size,
                    };
                    d.cmd_copy_buffer(cmd, src.buffer.inner.raw, host.inner.raw, &[region]);
                    prog._keep.push(src.buffer.clone());
                    prog.readbacks.push((host, src.size));
                    any_readback = true;
                }
                Command::Dispatch(disp) => {
                    let k = disp.kernel;
                    let p = pipelines[next_pipeline];
                    let qi = 2 * next_pipeline as u32;
                    next_pipeline += 1;
                    let mut uses = vec![];
                    let mut infos = vec![];
                    for b in k.bindings {
                        let slice = &disp
                            .bindings
                            .iter()
                            .find(|(n, _)| n == b.name)
                            .expect("validated")
                            .1;
                        uses.push(Use {
                            id: slice.buffer.id(),
                            read: b.access.reads(),
                            write: b.access.writes(),
                            stage: vk::PipelineStageFlags::COMPUTE_SHADER,
                            access: (if b.access.reads() {
                                vk::AccessFlags::SHADER_READ
                            } else {
                                vk::AccessFlags::empty()
                            }) | (if b.access.writes() {
                                vk::AccessFlags::SHADER_WRITE
                            } else {
                                vk::AccessFlags::empty()
                            }),
                        });
                        let view = if is_texel(b.descriptor_type) {
                            Some([prog.texel_view(slice)?])
                        } else {
                            None
                        };
                        infos.push((
                            b,
                            [vk::DescriptorBufferInfo {
                                buffer: slice.buffer.inner.raw,
                                offset: slice.offset,
                                range: slice.size,
                            }],
                            view,
                        ));
                        prog._keep.push(slice.buffer.clone());
                    }
                    if let Groups::Indirect(args) = &disp.groups {
                        uses.push(Use {
                            id: args.buffer.id(),
                            read: true,
                            write: false,
                            stage: vk::PipelineStageFlags::DRAW_INDIRECT,
                            access: vk::AccessFlags::INDIRECT_COMMAND_READ,
                        });
                        prog._keep.push(args.buffer.clone());
                    }
                    barrier(&mut tracker, &uses);
                    let layouts = [p.set_layout];
                    let set = d
                        .allocate_descriptor_sets(
                            &vk::DescriptorSetAllocateInfo::default()
                                .descriptor_pool(prog.desc_pool)
                                .set_layouts(&layouts),
                        )
                        .vk("vkAllocateDescriptorSets")?[0];
                    let writes: Vec<vk::WriteDescriptorSet> = infos
                        .iter()
                        .map(|(b, info, view)| {
                            let w = vk::WriteDescriptorSet::default()
                                .dst_set(set)
                                .dst_binding(b.binding)
                                .descriptor_type(vk::DescriptorType::from_raw(
                                    b.descriptor_type as i32,
                                ));
                            match view {
                                Some(v) => w.texel_buffer_view(v),
                                None => w.buffer_info(info),
                            }
                        })
                        .collect();
                    d.update_descriptor_sets(&writes, &[]);
                    d.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, p.pipeline);
                    d.cmd_bind_descriptor_sets(
                        cmd,
                        vk::PipelineBindPoint::COMPUTE,
                        p.layout,
                        0,
                        &[set],
                        &[],
                    );
                    if !disp.push.is_empty() {
                        d.cmd_push_constants(
                            cmd,
                            p.layout,
                            vk::ShaderStageFlags::COMPUTE,
                            0,
                            &disp.push,
                        );
                    }
                    if prog.query_pool != vk::QueryPool::null() {
                        d.cmd_write_timestamp(
                            cmd,
                            vk::PipelineStageFlags::COMPUTE_SHADER,
                            prog.query_pool,
                            qi,
                        );
                    }
                    match &disp.groups {
                        Groups::Direct(g) => d.cmd_dispatch(cmd, g[0], g[1], g[2]),
                        Groups::Indirect(a) => {
                            d.cmd_dispatch_indirect(cmd, a.buffer.inner.raw, a.offset)
                        }
                    }
                    if prog.query_pool != vk::QueryPool::null() {
                        d.cmd_write_timestamp(
                            cmd,
                            vk::PipelineStageFlags::COMPUTE_SHADER,
                            prog.query_pool,
                            qi + 1,
                        );
                    }
                    prog.labels.push((disp.label.clone(), disp.items));
                }
            }
        }
        if any_readback {
            let mb = vk::MemoryBarrier::default()
                .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
                .dst_access_mask(vk::AccessFlags::HOST_READ);
            d.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &[mb],
                &[],
                &[],
            );
        }
        d.end_command_buffer(cmd).vk("vkEndCommandBuffer")?;
        Ok(())
    }

    /// Submits a program, waits for it, and adds its dispatch times to the perf counters.
    /// Fails on a device loss, a hang, or any validation error reported meanwhile.
    pub fn run(&self, prog: &Program) -> Result<()> {
        let sh = &self.shared;
        let d = &sh.device;
        unsafe {
            d.reset_fences(&[prog.fence]).vk("vkResetFences")?;
            let cmds = [prog.cmd];
            let submit = [vk::SubmitInfo::default().command_buffers(&cmds)];
            {
                let q = sh
                    .queue
                    .lock()
                    .map_err(|_| Error::Invalid("queue lock poisoned".into()))?;
                match d.queue_submit(*q, &submit, prog.fence) {
                    Ok(()) => {}
                    Err(vk::Result::ERROR_DEVICE_LOST) => {
                        return Err(Error::DeviceLost(prog.pass_names()))
                    }
                    Err(e) => {
                        return Err(Error::Vk {
                            call: "vkQueueSubmit",
                            result: e,
                        })
                    }
                }
            }
            match d.wait_for_fences(&[prog.fence], true, RUN_TIMEOUT_S * 1_000_000_000) {
                Ok(()) => {}
                Err(vk::Result::TIMEOUT) => {
                    return Err(Error::Timeout {
                        secs: RUN_TIMEOUT_S,
                        passes: prog.pass_names(),
                    })
                }
                Err(vk::Result::ERROR_DEVICE_LOST) => {
                    return Err(Error::DeviceLost(prog.pass_names()))
                }
                Err(e) => {
                    return Err(Error::Vk {
                        call: "vkWaitForFences",
                        result: e,
                    })
                }
            }
            if prog.query_pool != vk::QueryPool::null() {
                let n = prog.labels.len();
                let mut ts = vec![0u64; 2 * n];
                d.get_query_pool_results(
                    prog.query_pool,
                    0,
                    &mut ts,
                    vk::QueryResultFlags::TYPE_64,
                )
                .vk("vkGetQueryPoolResults")?;
                let period = sh.info.timestamp_period_ns as f64;
                let mask = sh.timestamp_mask;
                let ns: Vec<f64> = (0..n)
                    .map(|i| {
                        ((ts[2 * i + 1] & mask).wrapping_sub(ts[2 * i] & mask) & mask) as f64
                            * period
                    })
                    .collect();
                if let Ok(mut perf) = sh.perf.lock() {
                    for ((label, items), t) in prog.labels.iter().zip(&ns) {
                        perf.add(label, *t, *items);
                    }
                }
                if let Ok(mut last) = prog.last_ns.lock() {
                    *last = ns;
                }
            }
        }
        self.check_validation()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn compute(id: u64, read: bool, write: bool) -> Use {
        Use {
            id,
            read,
            write,
            stage: vk::PipelineStageFlags::COMPUTE_SHADER,
            access: vk::AccessFlags::SHADER_READ | vk::AccessFlags::SHADER_WRITE,
        }
    }

    #[test]
    fn barriers_follow_hazards() {
        let mut t = Tracker::default();
        assert!(
            t.before(&[compute(1, false, true)]).is_none(),
            "first write"
        );
        assert!(
            t.before(&[compute(2, true, false)]).is_none(),
            "independent read"
        );
        let (src, dst, _) = t
            .before(&[compute(1, true, false)])
            .expect("read after write");
        assert!(
            src.contains(vk::PipelineStageFlags::COMPUTE_SHADER)
                && dst.contains(vk::PipelineStageFlags::COMPUTE_SHADER)
        );
        assert!(
            t.before(&[compute(1, true, false)]).is_none(),
            "read after read"
        );
        assert!(
            t.before(&[compute(1, false, true)]).is_some(),
            "write after read"
        );
        assert!(
            t.before(&[compute(1, false, true)]).is_some(),
            "write after write"
        );
        let (src, _, mb) = t
            .before(&[transfer(1, false)])
            .expect("copy after a dispatch's write");
        assert!(src.contains(vk::PipelineStageFlags::COMPUTE_SHADER));
        assert!(mb.src_access_mask.contains(vk::AccessFlags::SHADER_WRITE));
        let indirect = Use {
            id: 3,
            read: true,
            write: false,
            stage: vk::PipelineStageFlags::DRAW_INDIRECT,
            access: vk::AccessFlags::INDIRECT_COMMAND_READ,
        };
        assert!(t.before(&[compute(3, false, true)]).is_none());
        let (_, dst, mb) = t
            .before(&[indirect])
            .expect("indirect arguments after they are written");
        assert!(dst.contains(vk::PipelineStageFlags::DRAW_INDIRECT));
        assert!(mb
            .dst_access_mask
            .contains(vk::AccessFlags::INDIRECT_COMMAND_READ));
    }
}
