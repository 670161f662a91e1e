//! Stable LSD radix sort of key-value pairs on the device: 32-bit keys, or 64-bit keys
//! held as two u32 arrays (low and high words), sorting only the low `key_bits` bits.
//!
//! Each 8-bit digit takes three steps (reduce-then-scan, no decoupled look-back):
//! `sort_histogram` counts digits per block into a digit-major table, the engine's scan
//! turns the table into scatter bases, and `sort_scatter` moves every pair to its stable
//! position. Workgroups are one subgroup by default (any subgroup size), or several.
//! Pairs ping-pong between the caller's buffers and scratch; with an odd number of digit
//! passes the pairs are first copied to scratch, so the last pass writes the caller's buffers. The element count may live on the device.

use crate::error::{Error, Result};
use crate::kernel::KernelInfo;
use crate::kernels::{
    DISPATCH_ARGS, SORT_HISTOGRAM, SORT_HISTOGRAM_KEY64, SORT_HISTOGRAM_KEY64_LANES,
    SORT_HISTOGRAM_LANES, SORT_SCATTER, SORT_SCATTER_KEY64, SORT_SCATTER_KEY64_LANES,
    SORT_SCATTER_LANES,
};
use crate::ops::scan::{ArgsEntry, Count, DispatchArgsPush, Scan};
use crate::recording::{grid, Dispatch, Recording};
use crate::vk::{Buffer, Context, MemoryLocation};

crate::push_constants! {
    /// Mirror of `Push` in kernels/sort_histogram.comp and kernels/sort_scatter.comp.
    pub struct SortPush {
        pub shift: u32,
        pub bits: u32,
        pub capacity: u32,
        pub count_index: u32,
        pub block_keys: u32,
    }
}

/// Bits per digit pass, as in kernels/shared/radix.glsl.
pub const DIGIT_BITS: u32 = 8;

/// Most subgroups one scatter workgroup may hold (`MAX_SUBGROUPS` in sort_scatter.comp).
pub const MAX_SUBGROUPS_PER_GROUP: u32 = 8;

/// Most invocations of a lane-counter workgroup (`MAX_LANES` in the sort kernels).
pub const MAX_LANES: u32 = 16;

/// How a workgroup ranks the digits of its block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ranking {
    /// Lanes of a subgroup match equal digits with ballots and place one key each per round
    /// (the GPU path).
    Ballot,
    /// Each invocation ranks a contiguous chunk serially in its own counter column (the
    /// path for CPU devices, whose invocations are SIMD lanes of one core).
    LaneCounters,
}

#[derive(Clone, Copy, Debug)]
pub struct SortConfig {
    /// Keys per workgroup and block of the histogram table.
    pub block_keys: u32,
    /// Workgroup size in units of the device's subgroup size.
    pub subgroups_per_group: u32,
    pub ranking: Ranking,
}

impl SortConfig {
    /// CPU devices: lane counters over large blocks (fewer, longer workgroups). GPUs: ballots
    /// over smaller blocks to fill the machine.
    pub fn for_device(ctx: &Context) -> Self {
        let info = ctx.info();
        if info.is_cpu() {
            // Measured with sago-bench on lavapipe (2 cores, 4M pairs): 4096 keys per block
            // gave 13 Mpairs/s, 16384 gave 19, 32768 gave 20, 65536 gave 17.
            SortConfig {
                block_keys: 16384,
                subgroups_per_group: 1,
                ranking: Ranking::LaneCounters,
            }
        } else {
            SortConfig {
                block_keys: 1024,
                subgroups_per_group: 1,
                ranking: Ranking::Ballot,
            }
        }
    }

    fn kernels(&self, key64: bool) -> (&'static KernelInfo, &'static KernelInfo) {
        match (self.ranking, key64) {
            (Ranking::Ballot, false) => (&SORT_HISTOGRAM, &SORT_SCATTER),
            (Ranking::Ballot, true) => (&SORT_HISTOGRAM_KEY64, &SORT_SCATTER_KEY64),
            (Ranking::LaneCounters, false) => (&SORT_HISTOGRAM_LANES, &SORT_SCATTER_LANES),
            (Ranking::LaneCounters, true) => {
                (&SORT_HISTOGRAM_KEY64_LANES, &SORT_SCATTER_KEY64_LANES)
            }
        }
    }
}

/// The pairs to sort: `keys` (low words), optional `keys_hi` (high words, 64-bit keys) and
/// `values`, each holding at least the sort's capacity of u32.
pub struct SortBuffers<'a> {
    pub keys: &'a Buffer,
    pub keys_hi: Option<&'a Buffer>,
    pub values: &'a Buffer,
}

/// Digit passes needed for `key_bits`.
pub fn passes(key_bits: u32) -> u32 {
    key_bits.div_ceil(DIGIT_BITS)
}

pub struct RadixSort {
    capacity: u32,
    key64: bool,
    cfg: SortConfig,
    wg: u32,
    max_blocks: u32,
    hist: Buffer,
    scan: Scan,
    tmp_keys: Buffer,
    tmp_hi: Option<Buffer>,
    tmp_vals: Buffer,
    /// [0] host element count, [1] histogram-scan count (device counts).
    counts: Buffer,
    ctx: Context,
}

impl RadixSort {
    pub fn new(ctx: &Context, capacity: u32, key64: bool) -> Result<Self> {
        Self::with_config(ctx, capacity, key64, SortConfig::for_device(ctx))
    }

    pub fn with_config(ctx: &Context, capacity: u32, key64: bool, cfg: SortConfig) -> Result<Self> {
        let info = ctx.info();
        let max_elems = info.max_storage_buffer_range / 4;
        if capacity as u64 > max_elems {
            return Err(Error::Invalid(format!(
                "radix sort capacity {capacity} exceeds {max_elems} pairs, the most one binding of \
                 {} bytes (maxStorageBufferRange) holds",
                info.max_storage_buffer_range
            )));
        }
        let wg = info.subgroup_size * cfg.subgroups_per_group.max(1);
        if wg > info.max_workgroup_invocations
            || wg / info.min_subgroup_size.max(1) > MAX_SUBGROUPS_PER_GROUP
        {
            return Err(Error::Invalid(format!(
                "radix sort workgroup of {wg} invocations: at most {MAX_SUBGROUPS_PER_GROUP} subgroups of \
                 {}..{} lanes and {} invocations allowed",
                info.min_subgroup_size, info.max_subgroup_size, info.max_workgroup_invocations
            )));
        }
        if cfg.ranking == Ranking::LaneCounters && wg > MAX_LANES {
            return Err(Error::Invalid(format!(
                "lane-counter radix sort needs workgroups of at most {MAX_LANES} invocations, got {wg}"
            )));
        }
        if cfg.block_keys == 0 {
            return Err(Error::Invalid(
                "radix sort block_keys must be positive".into(),
            ));
        }
        let max_blocks = capacity.div_ceil(cfg.block_keys).max(1);
        let hist_len = 256u64 * max_blocks as u64;
        if hist_len > u32::MAX as u64 {
            return Err(Error::Invalid(format!(
                "radix sort histogram of {hist_len} entries is too large"
            )));
        }
        let bytes = capacity as u64 * 4;
        Ok(RadixSort {
            capacity,
            key64,
            cfg,
            wg,
            max_blocks,
            hist: ctx.buffer("sort.hist", hist_len * 4, MemoryLocation::Device)?,
            scan: Scan::new(ctx, hist_len as u32)?,
            tmp_keys: ctx.buffer("sort.tmp_keys", bytes, MemoryLocation::Device)?,
            tmp_hi: if key64 {
                Some(ctx.buffer("sort.tmp_keys_hi", bytes, MemoryLocation::Device)?)
            } else {
                None
            },
            tmp_vals: ctx.buffer("sort.tmp_values", bytes, MemoryLocation::Device)?,
            counts: ctx.buffer("sort.counts", 8, MemoryLocation::Device)?,
            ctx: ctx.clone(),
        })
    }

    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    /// Records a stable sort of the first `count` pairs by the low `key_bits` key bits.
    pub fn record(
        &self,
        rec: &mut Recording,
        bufs: &SortBuffers,
        count: &Count,
        key_bits: u32,
    ) -> Result<()> {
        let max_bits = if self.key64 { 64 } else { 32 };
        if key_bits == 0 || key_bits > max_bits {
            return Err(Error::Invalid(format!(
                "key_bits must be in 1..={max_bits}, got {key_bits}"
            )));
        }
        if bufs.keys_hi.is_some() != self.key64 {
            return Err(Error::Invalid(format!(
                "this sort was made for {}-bit keys; keys_hi must be {}",
                max_bits,
                if self.key64 { "given" } else { "absent" }
            )));
        }
        let need = self.capacity as u64 * 4;
        for b in [Some(bufs.keys), bufs.keys_hi, Some(bufs.values)]
            .into_iter()
            .flatten()
        {
            if b.size() < need {
                return Err(Error::Invalid(format!(
                    "sort buffer `{}` holds {} bytes; capacity {} needs {need}",
                    b.name(),
                    b.size(),
                    self.capacity
                )));
            }
        }
        if self.capacity == 0 {
            return Ok(());
        }
        let (count_buf, count_index, host_n) = count.resolve(rec, &self.counts, self.capacity);
        if host_n == Some(0) {
            return Ok(());
        }
        // Device counts: block count -> indirect args, and 256 × blocks -> the scan's count.
        let args = if host_n.is_none() {
            let entry = ArgsEntry {
                count_index,
                capacity: self.capacity,
                divisor: self.cfg.block_keys,
                repeats: 1,
                base: 0,
                max_groups: self.max_blocks,
                out_index: 1,
                mul: 256,
            };
            let entries = self
                .ctx
                .buffer("sort.args_entries", 32, MemoryLocation::Device)?;
            rec.write(&entries, 0, bytemuck::bytes_of(&entry));
            let args = self.ctx.buffer("sort.args", 12, MemoryLocation::Device)?;
            rec.dispatch(
                Dispatch::new(&DISPATCH_ARGS)
                    .groups([1, 1, 1])
                    .bind("count_buf", &count_buf)
                    .bind("entries", &entries)
                    .bind("args", &args)
                    .bind("counts_out", &self.counts)
                    .push(&DispatchArgsPush { num_entries: 1 })
                    .label("sort_dispatch_args"),
            );
            Some(args)
        } else {
            None
        };
        let scan_count = match host_n {
            Some(n) => Count::Host(256 * n.div_ceil(self.cfg.block_keys)),
            None => Count::Device {
                buffer: self.counts.clone(),
                index: 1,
            },
        };
        let groups = |d: Dispatch| match (&args, host_n) {
            (Some(a), _) => d.indirect(a.all()),
            (None, Some(n)) => d.groups(grid(n.div_ceil(self.cfg.block_keys))),
            (None, None) => unreachable!("device counts always have arguments"),
        };
        let (hist_k, scatter_k) = self.cfg.kernels(self.key64);
        let user = (
            bufs.keys.clone(),
            bufs.keys_hi.cloned(),
            bufs.values.clone(),
        );
        let tmp = (
            self.tmp_keys.clone(),
            self.tmp_hi.clone(),
            self.tmp_vals.clone(),
        );
        let n_passes = passes(key_bits);
        let items = host_n.unwrap_or(0) as u64;
        // With an odd number of passes, start from a copy in scratch so that the last pass
        // lands in the caller's buffers; pairs past a device count are then left untouched.
        let start_in_tmp = n_passes % 2 == 1;
        if start_in_tmp {
            let bytes = host_n.unwrap_or(self.capacity) as u64 * 4;
            rec.copy(bufs.keys.slice(..bytes), self.tmp_keys.slice(..bytes));
            rec.copy(bufs.values.slice(..bytes), self.tmp_vals.slice(..bytes));
            if let (Some(t), Some(u)) = (&self.tmp_hi, bufs.keys_hi) {
                rec.copy(u.slice(..bytes), t.slice(..bytes));
            }
        }
        for p in 0..n_passes {
            let (src, dst) = if (p % 2 == 0) != start_in_tmp {
                (&user, &tmp)
            } else {
                (&tmp, &user)
            };
            let push = SortPush {
                shift: p * DIGIT_BITS,
                bits: (key_bits - p * DIGIT_BITS).min(DIGIT_BITS),
                capacity: self.capacity,
                count_index,
                block_keys: self.cfg.block_keys,
            };
            let mut h = Dispatch::new(hist_k)
                .spec("local_size_x", self.wg)
                .label(hist_k.name)
                .full_subgroups()
                .bind("count_buf", &count_buf)
                .bind("keys", &src.0)
                .bind("hist", &self.hist)
                .push(&push)
                .items(items);
            if self.key64 {
                h = h.bind("keys_hi", src.1.as_ref().expect("key64"));
            }
            rec.dispatch(groups(h));
            self.scan
                .record(rec, &self.hist.all(), &self.hist.all(), &scan_count, None)?;
            let mut s = Dispatch::new(scatter_k)
                .spec("local_size_x", self.wg)
                .full_subgroups()
                .bind("count_buf", &count_buf)
                .bind("offsets", &self.hist)
                .bind("keys_in", &src.0)
                .bind("vals_in", &src.2)
                .bind("keys_out", &dst.0)
                .bind("vals_out", &dst.2)
                .push(&push)
                .items(items);
            if self.key64 {
                s = s
                    .bind("keys_hi_in", src.1.as_ref().expect("key64"))
                    .bind("keys_hi_out", dst.1.as_ref().expect("key64"));
            }
            rec.dispatch(groups(s));
        }
        Ok(())
    }
}
