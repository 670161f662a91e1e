//! Recordings: the device-independent list of work a stage wants done (writes, fills,
//! copies, direct and indirect dispatches, read-backs). Stages only append here; the
//! executor in `vk/` turns a recording into a [`crate::Program`], deriving barriers
//! from the reflected access of every binding.

use crate::kernel::KernelInfo;
use crate::vk::{Buffer, BufferSlice};

/// Most workgroups along x in one dispatch; larger counts become a 2D grid that kernels
/// flatten with `flat_workgroup_id()` (kernels/shared/common.glsl).
pub const MAX_GROUPS_X: u32 = 32768;

/// A 2D grid of at least `groups` workgroups, x ≤ [`MAX_GROUPS_X`].
pub fn grid(groups: u32) -> [u32; 3] {
    if groups == 0 {
        return [0, 1, 1];
    }
    let x = groups.min(MAX_GROUPS_X);
    [x, groups.div_ceil(x), 1]
}

#[derive(Clone, Debug)]
pub(crate) enum Groups {
    Direct([u32; 3]),
    Indirect(BufferSlice),
}

/// One dispatch of a kernel: bindings by name, push constants, specialization.
#[derive(Clone, Debug)]
pub struct Dispatch {
    pub(crate) kernel: &'static KernelInfo,
    pub(crate) spec: Vec<(String, u32)>,
    pub(crate) full_subgroups: bool,
    pub(crate) groups: Groups,
    pub(crate) bindings: Vec<(String, BufferSlice)>,
    pub(crate) push: Vec<u8>,
    pub(crate) label: String,
    pub(crate) items: u64,
}

impl Dispatch {
    pub fn new(kernel: &'static KernelInfo) -> Self {
        Dispatch {
            kernel,
            spec: vec![],
            full_subgroups: false,
            groups: Groups::Direct([0, 1, 1]),
            bindings: vec![],
            push: vec![],
            label: kernel.name.to_string(),
            items: 0,
        }
    }

    /// Sets a specialization constant by its GLSL name (`local_size_x` for
    /// `layout(local_size_x_id = N)`).
    pub fn spec(mut self, name: &str, value: u32) -> Self {
        self.spec.push((name.to_string(), value));
        self
    }

    /// Asks for full subgroups (VK_PIPELINE_SHADER_STAGE_CREATE_REQUIRE_FULL_SUBGROUPS) where
    /// the device supports it.
    pub fn full_subgroups(mut self) -> Self {
        self.full_subgroups = true;
        self
    }

    pub fn groups(mut self, groups: [u32; 3]) -> Self {
        self.groups = Groups::Direct(groups);
        self
    }

    /// Workgroup counts read by the device from `args` (three u32: x, y, z).
    pub fn indirect(mut self, args: BufferSlice) -> Self {
        self.groups = Groups::Indirect(args);
        self
    }

    pub fn bind(mut self, name: &str, slice: impl Into<BufferSlice>) -> Self {
        self.bindings.push((name.to_string(), slice.into()));
        self
    }

    pub fn push<T: bytemuck::Pod>(mut self, value: &T) -> Self {
        self.push = bytemuck::bytes_of(value).to_vec();
        self
    }

    /// Label under which its time is counted (default: the kernel name).
    pub fn label(mut self, label: impl Into<String>) -> Self {
        self.label = label.into();
        self
    }

    /// Elements this dispatch processes, for throughput in perf reports.
    pub fn items(mut self, items: u64) -> Self {
        self.items = items;
        self
    }
}

#[derive(Clone, Debug)]
pub(crate) enum Command {
    Write { dst: BufferSlice, data: Vec<u8> },
    Fill { dst: BufferSlice, value: u32 },
    Copy { src: BufferSlice, dst: BufferSlice },
    Dispatch(Box<Dispatch>),
    ReadBack { src: BufferSlice },
}

/// Handle to a read-back region of a program, see [`crate::Program::read`].
#[derive(Clone, Copy, Debug)]
pub struct ReadBack(pub(crate) usize);

#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub(crate) cmds: Vec<Command>,
    pub(crate) readbacks: usize,
}

impl Recording {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn is_empty(&self) -> bool {
        self.cmds.is_empty()
    }

    /// Uploads `data` to `buf` at `offset` each time the program runs (through staging memory
    /// filled once, when the program is built).
    pub fn write(&mut self, buf: &Buffer, offset: u64, data: &[u8]) {
        if data.is_empty() {
            return;
        }
        self.cmds.push(Command::Write {
            dst: buf.slice(offset..offset + data.len() as u64),
            data: data.to_vec(),
        });
    }

    /// Fills a slice (offset and size multiples of 4) with a u32 value.
    pub fn fill(&mut self, dst: impl Into<BufferSlice>, value: u32) {
        let dst = dst.into();
        if dst.size > 0 {
            self.cmds.push(Command::Fill { dst, value });
        }
    }

    pub fn copy(&mut self, src: impl Into<BufferSlice>, dst: impl Into<BufferSlice>) {
        let (src, dst) = (src.into(), dst.into());
        if src.size > 0 {
            self.cmds.push(Command::Copy { src, dst });
        }
    }

    pub fn dispatch(&mut self, d: Dispatch) {
        self.cmds.push(Command::Dispatch(Box::new(d)));
    }

    /// Copies a slice into host memory at this point of the program.
    pub fn read_back(&mut self, src: &BufferSlice) -> ReadBack {
        self.cmds.push(Command::ReadBack { src: src.clone() });
        self.readbacks += 1;
        ReadBack(self.readbacks - 1)
    }
}
