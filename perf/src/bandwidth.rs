//! The device's memory ceilings, measured beside the radix sort in `sago-bench sort`: a
//! transfer-queue copy (`vkCmdCopyBuffer`), streaming compute copies of words and of
//! uvec4s, and a gather and a scatter through a random permutation (the sort's access
//! pattern). Each pattern's result is checked against its CPU twin before it is timed.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use sago_engine::ops::bandwidth::{record_move, Pattern};
use sago_engine::reference::bandwidth::move_words;
use sago_engine::{Context, MemoryLocation, Recording};
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// GB/s (bytes read + written) of each way of moving memory, median of `reps` runs.
pub struct Bandwidth {
    /// `vkCmdCopyBuffer`, by wall clock around its submission.
    pub copy_cmd: f64,
    /// The `bandwidth` kernel, per [`Pattern::ALL`].
    pub kernel: Vec<(Pattern, f64)>,
}

impl Bandwidth {
    pub fn of(&self, p: Pattern) -> f64 {
        self.kernel
            .iter()
            .find(|(q, _)| *q == p)
            .map(|(_, g)| *g)
            .unwrap_or(f64::NAN)
    }

    /// The best streaming rate of a kernel (the copy command is not a kernel: a sort's
    /// passes move their bytes through shader loads and stores).
    pub fn streaming(&self) -> f64 {
        self.of(Pattern::Copy)
            .max(self.of(Pattern::U64))
            .max(self.of(Pattern::Vec4))
            .max(self.of(Pattern::Vec4Loop))
    }

    pub fn json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("copy_cmd".into(), json!(self.copy_cmd));
        for (p, g) in &self.kernel {
            m.insert(p.name().into(), json!(g));
        }
        serde_json::Value::Object(m)
    }

    pub fn line(&self) -> String {
        let mut s = format!("vkCmdCopyBuffer {:.2}", self.copy_cmd);
        for (p, g) in &self.kernel {
            s += &format!(", {} {g:.2}", p.name());
        }
        s + " GB/s"
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Measures every pattern on `words` 32-bit words (rounded up to a multiple of 4).
pub fn measure(ctx: &Context, words: usize, reps: usize) -> Res<Bandwidth> {
    let words = words.max(4).next_multiple_of(4);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(words as u64);
    let src: Vec<u32> = (0..words as u32)
        .map(|i| i.wrapping_mul(2_654_435_761))
        .collect();
    let mut idx: Vec<u32> = (0..words as u32).collect();
    idx.shuffle(&mut rng);
    let src_b = ctx.buffer_from("bench.bw_src", &src)?;
    let idx_b = ctx.buffer_from("bench.bw_idx", &idx)?;
    let dst = ctx.buffer("bench.bw_dst", words as u64 * 4, MemoryLocation::Device)?;
    let time = |rec: &Recording| -> Res<f64> {
        let prog = ctx.build(rec)?;
        ctx.run(&prog)?; // first touch
        let mut t = vec![];
        for _ in 0..reps.max(1) {
            ctx.run(&prog)?;
            t.push(prog.last_gpu_ns() * 1e-9);
        }
        Ok(median(t))
    };
    // Copies carry no timestamps (those bracket dispatches), so the copy command is timed
    // by wall clock around the submission: an upper bound on its time.
    let mut rec = Recording::new();
    rec.copy(&src_b, &dst);
    let prog = ctx.build(&rec)?;
    ctx.run(&prog)?;
    let mut t = vec![];
    for _ in 0..reps.max(1) {
        let t0 = std::time::Instant::now();
        ctx.run(&prog)?;
        t.push(t0.elapsed().as_secs_f64());
    }
    drop(prog);
    let copy_cmd = 8.0 * words as f64 / median(t) / 1e9;
    let mut kernel = vec![];
    for p in Pattern::ALL {
        if p == Pattern::U64 && !ctx.info().shader_int64 {
            continue;
        }
        let mut rec = Recording::new();
        record_move(&mut rec, p, &src_b, &dst, Some(&idx_b), words as u32)?;
        let s = time(&rec)?;
        let got: Vec<u32> = ctx.download_vec(&dst, words)?;
        if got != move_words(p, &src, &idx) {
            return Err(format!("bandwidth kernel `{}` moved the wrong words", p.name()).into());
        }
        kernel.push((p, p.bytes_per_word() as f64 * words as f64 / s / 1e9));
    }
    Ok(Bandwidth { copy_cmd, kernel })
}
