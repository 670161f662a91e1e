//! Exclusive prefix sum of u32 on the device (reduce-then-scan, recursive over levels).
//!
//! Level 0 is the caller's array; level k+1 holds one sum per block of level k (a block is
//! `scan_reduce`'s workgroup size × ITEMS elements, 4096 by default). For each level:
//! `scan_reduce` writes block sums, the next level is scanned in place, and
//! `scan_downsweep` writes the exclusive scan plus each block's prefix. The last level fits
//! one block and writes the grand total. Arrays longer than one binding's range are
//! processed in windows of whole blocks. The element count comes from the host or from a
//! device buffer; in the latter case `dispatch_args` sizes every dispatch on the device.

use crate::error::{Error, Result};
use crate::kernels::{DISPATCH_ARGS, SCAN_DOWNSWEEP, SCAN_REDUCE};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, BufferSlice, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/shared/scan.glsl.
    pub struct ScanPush {
        pub count_index: u32,
        pub capacity: u32,
        pub level: u32,
        pub elem_base: u32,
        pub block_base: u32,
        pub flags: u32,
        pub total_index: u32,
    }
}

crate::push_constants! {
    /// Mirror of `Push` in kernels/dispatch_args.comp.
    pub struct DispatchArgsPush {
        pub num_entries: u32,
    }
}

/// Mirror of `Entry` in kernels/dispatch_args.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ArgsEntry {
    pub count_index: u32,
    pub capacity: u32,
    pub divisor: u32,
    pub repeats: u32,
    pub base: u32,
    pub max_groups: u32,
    pub out_index: u32,
    pub mul: u32,
}

/// Sentinel of [`ArgsEntry::out_index`]: write no dependent count.
pub const NO_OUTPUT: u32 = u32::MAX;

const HAS_PREFIX: u32 = 1;
const WRITE_TOTAL: u32 = 2;

/// Where an element count comes from.
#[derive(Clone, Debug)]
pub enum Count {
    /// Known on the host when recording.
    Host(u32),
    /// `buffer[index]` (u32), produced on the device; dispatches are sized indirectly.
    Device { buffer: Buffer, index: u32 },
}

impl Count {
    /// The buffer and index kernels read the count from, and the count when the host knows
    /// it (clamped to `capacity`). A host count is first written to `host_buf[0]`.
    pub(crate) fn resolve(
        &self,
        rec: &mut Recording,
        host_buf: &Buffer,
        capacity: u32,
    ) -> (Buffer, u32, Option<u32>) {
        match self {
            Count::Host(n) => {
                rec.write(host_buf, 0, &n.to_le_bytes());
                (host_buf.clone(), 0, Some((*n).min(capacity)))
            }
            Count::Device { buffer, index } => (buffer.clone(), *index, None),
        }
    }
}

/// Element count of scan level `level` for a level-0 count `n` (as `level_count` in
/// kernels/shared/common.glsl).
pub fn level_count(mut n: u32, level: u32, block: u32) -> u32 {
    for _ in 0..level {
        n = n.div_ceil(block);
    }
    n
}

/// Most elements of one scan block (`SCAN_MAX_BLOCK` in kernels/shared/scan.glsl).
pub const SCAN_MAX_BLOCK: u32 = 4096;

/// Workgroup size and elements per invocation of the scan kernels on this device.
/// Measured with `sago-bench scan` on lavapipe (2 cores): 256 × 16 gave 38 Melem/s at 16M,
/// 64 × 64 gave 56, 8 × 512 (one subgroup per workgroup, no cross-subgroup barriers) 75.
/// GPUs keep 256 × 16, a common choice for reduce-then-scan.
pub fn scan_shape(ctx: &Context) -> (u32, u32) {
    let info = ctx.info();
    if info.is_cpu() {
        let wg = info.subgroup_size.clamp(1, SCAN_MAX_BLOCK);
        (wg, SCAN_MAX_BLOCK / wg)
    } else {
        (256, 16)
    }
}

/// A scan of up to `capacity` elements, with its scratch buffers.
pub struct Scan {
    capacity: u32,
    wg: u32,
    items: u32,
    block: u32,
    /// Elements per window (whole blocks within one binding range).
    window: u32,
    /// `sums[k]` holds level k+1.
    sums: Vec<Buffer>,
    host_count: Buffer,
    scratch_total: Buffer,
    ctx: Context,
}

struct Pass {
    level: u32,
    reduce: bool,
    elem_base: u32,
    block_base: u32,
    max_blocks: u32,
    flags: u32,
}

impl Scan {
    pub fn new(ctx: &Context, capacity: u32) -> Result<Scan> {
        let (wg, items) = scan_shape(ctx);
        Self::with_shape(ctx, capacity, wg, items)
    }

    /// A scan with workgroups of `wg` invocations scanning `items` elements each.
    pub fn with_shape(ctx: &Context, capacity: u32, wg: u32, items: u32) -> Result<Scan> {
        let block = wg.saturating_mul(items);
        if wg == 0
            || items == 0
            || block > SCAN_MAX_BLOCK
            || wg > ctx.info().max_workgroup_invocations
        {
            return Err(Error::Invalid(format!(
                "scan shape {wg} x {items}: need a workgroup of at most {} invocations and a block of at most \
                 {SCAN_MAX_BLOCK} elements",
                ctx.info().max_workgroup_invocations
            )));
        }
        let range = ctx.info().max_storage_buffer_range;
        let window = ((range / 4) / block as u64 * block as u64).min(u32::MAX as u64) as u32;
        if window == 0 {
            return Err(Error::Invalid(format!(
                "maxStorageBufferRange {range} is below one scan block of {block} u32"
            )));
        }
        let mut sums = vec![];
        let mut cap = capacity;
        let mut level = 1;
        while cap > block {
            cap = cap.div_ceil(block);
            sums.push(ctx.buffer(
                &format!("scan.level{level}"),
                cap as u64 * 4,
                MemoryLocation::Device,
            )?);
            level += 1;
        }
        Ok(Scan {
            capacity,
            wg,
            items,
            block,
            window,
            host_count: ctx.buffer("scan.count", 4, MemoryLocation::Device)?,
            scratch_total: ctx.buffer("scan.total", 4, MemoryLocation::Device)?,
            sums,
            ctx: ctx.clone(),
        })
    }

    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    /// Elements per block (one workgroup's share) on this device.
    pub fn block(&self) -> u32 {
        self.block
    }

    /// The passes of a scan of level `level` with capacity `cap`, in execution order.
    fn passes(&self, level: u32, cap: u32, out: &mut Vec<Pass>) {
        let windows =
            |cap: u32| (0..cap.div_ceil(self.window).max(1)).map(move |w| w * self.window);
        if cap <= self.block {
            out.push(Pass {
                level,
                reduce: false,
                elem_base: 0,
                block_base: 0,
                max_blocks: 1,
                flags: WRITE_TOTAL,
            });
            return;
        }
        let wb = self.window / self.block;
        for base in windows(cap) {
            out.push(Pass {
                level,
                reduce: true,
                elem_base: base,
                block_base: base / self.block,
                max_blocks: wb,
                flags: 0,
            });
        }
        self.passes(level + 1, cap.div_ceil(self.block), out);
        for base in windows(cap) {
            out.push(Pass {
                level,
                reduce: false,
                elem_base: base,
                block_base: base / self.block,
                max_blocks: wb,
                flags: HAS_PREFIX,
            });
        }
    }

    /// Records `dst = exclusive_scan(src)` over the first `count` u32 (clamped to the
    /// capacity). `src` and `dst` may be the same slice. With `total`, the sum of all
    /// elements goes to `total.0[total.1]` (u32).
    pub fn record(
        &self,
        rec: &mut Recording,
        src: &BufferSlice,
        dst: &BufferSlice,
        count: &Count,
        total: Option<(&Buffer, u32)>,
    ) -> Result<()> {
        let need = self.capacity as u64 * 4;
        for (what, s) in [("source", src), ("destination", dst)] {
            if s.size < need {
                return Err(Error::Invalid(format!(
                    "scan {what} `{}` is a {}-byte slice; the scan's capacity of {} u32 needs {need}",
                    s.buffer.name(),
                    s.size,
                    self.capacity
                )));
            }
        }
        if self.capacity == 0 {
            if let Some((b, i)) = total {
                rec.fill(b.slice(i as u64 * 4..i as u64 * 4 + 4), 0);
            }
            return Ok(());
        }
        let mut passes = vec![];
        self.passes(0, self.capacity, &mut passes);

        let (count_buf, count_index, host_n) = count.resolve(rec, &self.host_count, self.capacity);
        let mut args_buf = None;
        // Device counts: one dispatch_args entry per windowed pass.
        if host_n.is_none() {
            let entries: Vec<ArgsEntry> = passes
                .iter()
                .map(|p| ArgsEntry {
                    count_index,
                    capacity: self.capacity,
                    divisor: self.block,
                    repeats: p.level + 1,
                    base: p.block_base,
                    max_groups: p.max_blocks,
                    out_index: NO_OUTPUT,
                    mul: 0,
                })
                .collect();
            let entries_buf = self.ctx.buffer(
                "scan.args_entries",
                (entries.len() * 32) as u64,
                MemoryLocation::Device,
            )?;
            rec.write(&entries_buf, 0, bytemuck::cast_slice(&entries));
            let args = self.ctx.buffer(
                "scan.args",
                (entries.len() * 12) as u64,
                MemoryLocation::Device,
            )?;
            rec.dispatch(
                Dispatch::new(&DISPATCH_ARGS)
                    .groups(grid(
                        (entries.len() as u32).div_ceil(DISPATCH_ARGS.local_size[0]),
                    ))
                    .bind("count_buf", &count_buf)
                    .bind("entries", &entries_buf)
                    .bind("args", &args)
                    .bind("counts_out", &self.scratch_total)
                    .push(&DispatchArgsPush {
                        num_entries: entries.len() as u32,
                    })
                    .label("scan_dispatch_args"),
            );
            args_buf = Some(args);
        }
        let (total_buf, total_index) = match total {
            Some((b, i)) => (b.clone(), i),
            None => (self.scratch_total.clone(), 0),
        };

        let level_buf = |level: u32| -> BufferSlice {
            if level == 0 {
                dst.clone()
            } else {
                self.sums[level as usize - 1].all()
            }
        };
        for (i, p) in passes.iter().enumerate() {
            let cap = level_count(self.capacity, p.level, self.block);
            // Level 0 reads the caller's source until its downsweep; higher levels are in place.
            let input = if p.level == 0 {
                src.clone()
            } else {
                level_buf(p.level)
            };
            let window = |s: &BufferSlice| -> BufferSlice {
                let start = s.offset + p.elem_base as u64 * 4;
                let end = (s.offset + cap.min(p.elem_base.saturating_add(self.window)) as u64 * 4)
                    .min(s.offset + s.size)
                    .max(start + 4);
                s.buffer.slice(start..end.min(s.buffer.size()))
            };
            let push = ScanPush {
                count_index,
                capacity: self.capacity,
                level: p.level,
                elem_base: p.elem_base,
                block_base: p.block_base,
                flags: p.flags,
                total_index,
            };
            let mut d = if p.reduce {
                Dispatch::new(&SCAN_REDUCE)
                    .bind("src", window(&input))
                    .bind("sums", &self.sums[p.level as usize])
                    .label("scan_reduce")
            } else {
                let prefix = if p.flags & HAS_PREFIX != 0 {
                    self.sums[p.level as usize].all()
                } else {
                    self.host_count.all()
                };
                Dispatch::new(&SCAN_DOWNSWEEP)
                    .bind("src", window(&input))
                    .bind("dst", window(&level_buf(p.level)))
                    .bind("prefix", prefix)
                    .bind("total_buf", &total_buf)
                    .label("scan_downsweep")
            };
            d = d
                .spec("local_size_x", self.wg)
                .spec("ITEMS", self.items)
                .bind("count_buf", &count_buf)
                .push(&push);
            if p.level == 0 {
                d = d.items(match host_n {
                    Some(n) => (n.saturating_sub(p.elem_base)).min(self.window) as u64,
                    None => 0,
                });
            }
            match host_n {
                Some(n) => {
                    let mut nk = n;
                    for _ in 0..p.level {
                        nk = nk.div_ceil(self.block);
                    }
                    let blocks = nk
                        .div_ceil(self.block)
                        .saturating_sub(p.block_base)
                        .min(p.max_blocks);
                    let blocks = if p.flags & WRITE_TOTAL != 0 {
                        1
                    } else {
                        blocks
                    };
                    if blocks == 0 {
                        continue;
                    }
                    d = d.groups(grid(blocks));
                }
                None => {
                    if p.flags & WRITE_TOTAL != 0 {
                        d = d.groups([1, 1, 1]);
                    } else {
                        let args = args_buf
                            .as_ref()
                            .expect("device counts record their arguments above");
                        d = d.indirect(args.slice(i as u64 * 12..i as u64 * 12 + 12));
                    }
                }
            }
            rec.dispatch(d);
        }
        Ok(())
    }
}
