//! Memory ceilings for benchmarks (kernel `bandwidth`): a streaming copy of 32-bit words or
//! of uvec4s, and a gather or scatter through an index list. `sago-bench sort` reads the
//! radix sort's bytes per pass against these, measured in the same run.

use crate::kernels::{
    BANDWIDTH, BANDWIDTH_GATHER, BANDWIDTH_SCATTER, BANDWIDTH_U64, BANDWIDTH_VEC4,
    BANDWIDTH_VEC4_LOOP,
};
use crate::recording::grid;
use crate::{Buffer, Dispatch, Error, Recording, Result};

crate::push_constants! {
    /// Mirror of `Push` in kernels/bandwidth.comp.
    pub struct BandwidthPush {
        pub count: u32,
    }
}

/// Workgroups of the `Vec4Loop` pattern.
pub const LOOP_GROUPS: u32 = 16;

/// How the `bandwidth` kernel moves words from `src` to `dst`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    /// dst[i] = src[i], one word per invocation.
    Copy,
    /// dst[i] = src[i], two words per invocation (a uint64_t; needs shaderInt64).
    U64,
    /// dst[i] = src[i], four words per invocation (a uvec4).
    Vec4,
    /// As `Vec4` from a fixed grid of `LOOP_GROUPS` workgroups, each invocation striding
    /// over the buffer: the cost of starting workgroups left out.
    Vec4Loop,
    /// dst[i] = src[idx[i]].
    Gather,
    /// dst[idx[i]] = src[i].
    Scatter,
}

impl Pattern {
    pub const ALL: [Pattern; 6] = [
        Pattern::Copy,
        Pattern::U64,
        Pattern::Vec4,
        Pattern::Vec4Loop,
        Pattern::Gather,
        Pattern::Scatter,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Pattern::Copy => "copy",
            Pattern::U64 => "copy_u64",
            Pattern::Vec4 => "copy_vec4",
            Pattern::Vec4Loop => "copy_vec4_loop",
            Pattern::Gather => "gather",
            Pattern::Scatter => "scatter",
        }
    }

    /// 32-bit words one invocation moves.
    pub fn words_per_invocation(self) -> u32 {
        match self {
            Pattern::U64 => 2,
            Pattern::Vec4 | Pattern::Vec4Loop => 4,
            Pattern::Copy | Pattern::Gather | Pattern::Scatter => 1,
        }
    }

    /// Bytes read and written per word moved (the index word included).
    pub fn bytes_per_word(self) -> u64 {
        match self {
            Pattern::Copy | Pattern::U64 | Pattern::Vec4 | Pattern::Vec4Loop => 8,
            Pattern::Gather | Pattern::Scatter => 12,
        }
    }
}

/// Records the move of `words` 32-bit words from `src` to `dst` in `pattern`; `idx` (needed
/// by gather and scatter) must hold indices below `words`, a multiple of the pattern's
/// [`Pattern::words_per_invocation`]; `U64` needs a device with shaderInt64.
pub fn record_move(
    rec: &mut Recording,
    pattern: Pattern,
    src: &Buffer,
    dst: &Buffer,
    idx: Option<&Buffer>,
    words: u32,
) -> Result<()> {
    let what = format!("bandwidth `{}` of {words} words", pattern.name());
    if words == 0 {
        return Ok(());
    }
    let need = words as u64 * 4;
    for b in [Some(src), Some(dst), idx].into_iter().flatten() {
        if b.size() < need {
            return Err(Error::Invalid(format!(
                "{what}: `{}` holds {} bytes, {need} needed",
                b.name(),
                b.size()
            )));
        }
    }
    let unit = pattern.words_per_invocation();
    if !words.is_multiple_of(unit) {
        return Err(Error::Invalid(format!(
            "{what}: this pattern moves {unit} words per invocation; {words} is not a multiple"
        )));
    }
    let count = words / unit;
    let kernel = match pattern {
        Pattern::Copy => &BANDWIDTH,
        Pattern::U64 => &BANDWIDTH_U64,
        Pattern::Vec4 => &BANDWIDTH_VEC4,
        Pattern::Vec4Loop => &BANDWIDTH_VEC4_LOOP,
        Pattern::Gather => &BANDWIDTH_GATHER,
        Pattern::Scatter => &BANDWIDTH_SCATTER,
    };
    let mut d = Dispatch::new(kernel)
        .groups(grid(if pattern == Pattern::Vec4Loop {
            count.div_ceil(256).min(LOOP_GROUPS)
        } else {
            count.div_ceil(256)
        }))
        .bind("src", src)
        .bind("dst", dst)
        .push(&BandwidthPush { count })
        .label(format!("bandwidth_{}", pattern.name()))
        .items(words as u64);
    if matches!(pattern, Pattern::Gather | Pattern::Scatter) {
        let idx = idx.ok_or_else(|| Error::Invalid(format!("{what}: needs an index buffer")))?;
        d = d.bind("idx", idx);
    }
    rec.dispatch(d);
    Ok(())
}
