//! Perf counters: GPU time per labelled dispatch, from timestamp queries written around
//! every dispatch of a program. Aggregated per label (the kernel name unless given).

use std::collections::BTreeMap;

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Counter {
    pub calls: u64,
    pub total_ns: f64,
    /// Elements processed, as declared by the dispatch (0 when not declared).
    pub items: u64,
}

#[derive(Clone, Debug, Default)]
pub struct PerfCounters {
    pub kernels: BTreeMap<String, Counter>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct PerfRow {
    pub kernel: String,
    pub calls: u64,
    pub total_ms: f64,
    pub mean_us: f64,
    pub share: f64,
    /// Declared elements per second of kernel time, when the dispatches declared items.
    pub items_per_s: Option<f64>,
}

impl PerfCounters {
    pub fn add(&mut self, label: &str, ns: f64, items: u64) {
        let c = self.kernels.entry(label.to_string()).or_default();
        c.calls += 1;
        c.total_ns += ns;
        c.items += items;
    }

    pub fn merge(&mut self, other: &PerfCounters) {
        for (k, v) in &other.kernels {
            let c = self.kernels.entry(k.clone()).or_default();
            c.calls += v.calls;
            c.total_ns += v.total_ns;
            c.items += v.items;
        }
    }

    /// The counters summed per group, each label's group named by `group` (e.g. the
    /// kernel, the label's first word, with a phase).
    pub fn grouped(&self, group: impl Fn(&str) -> String) -> PerfCounters {
        let mut out = PerfCounters::default();
        for (label, c) in &self.kernels {
            let e = out.kernels.entry(group(label)).or_default();
            e.calls += c.calls;
            e.total_ns += c.total_ns;
            e.items += c.items;
        }
        out
    }

    /// What was added since `earlier`, a snapshot of the same counters.
    pub fn since(&self, earlier: &PerfCounters) -> PerfCounters {
        let mut out = PerfCounters::default();
        for (k, v) in &self.kernels {
            let e = earlier.kernels.get(k).cloned().unwrap_or_default();
            if v.calls > e.calls {
                out.kernels.insert(
                    k.clone(),
                    Counter {
                        calls: v.calls - e.calls,
                        total_ns: (v.total_ns - e.total_ns).max(0.0),
                        items: v.items.saturating_sub(e.items),
                    },
                );
            }
        }
        out
    }

    pub fn total_ns(&self) -> f64 {
        self.kernels.values().map(|c| c.total_ns).sum()
    }

    /// Rows sorted by total time, largest first.
    pub fn rows(&self) -> Vec<PerfRow> {
        let total = self.total_ns();
        let mut rows: Vec<PerfRow> = self
            .kernels
            .iter()
            .map(|(k, c)| PerfRow {
                kernel: k.clone(),
                calls: c.calls,
                total_ms: c.total_ns / 1e6,
                mean_us: if c.calls > 0 {
                    c.total_ns / c.calls as f64 / 1e3
                } else {
                    0.0
                },
                share: if total > 0.0 { c.total_ns / total } else { 0.0 },
                items_per_s: (c.items > 0 && c.total_ns > 0.0)
                    .then(|| c.items as f64 / (c.total_ns * 1e-9)),
            })
            .collect();
        rows.sort_by(|a, b| {
            b.total_ms
                .total_cmp(&a.total_ms)
                .then(a.kernel.cmp(&b.kernel))
        });
        rows
    }

    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<28} {:>8} {:>12} {:>12} {:>7} {:>14}\n",
            "kernel", "calls", "total ms", "mean us", "share", "items/s"
        );
        for r in self.rows() {
            s += &format!(
                "{:<28} {:>8} {:>12.3} {:>12.2} {:>6.1}% {:>14}\n",
                r.kernel,
                r.calls,
                r.total_ms,
                r.mean_us,
                r.share * 100.0,
                r.items_per_s
                    .map(|v| format!("{v:.3e}"))
                    .unwrap_or_else(|| "-".into())
            );
        }
        s += &format!(
            "{:<28} {:>8} {:>12.3}\n",
            "total",
            "",
            self.total_ns() / 1e6
        );
        s
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "total_ms": self.total_ns() / 1e6,
            "kernels": self.rows(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::PerfCounters;

    #[test]
    fn grouped_sums_the_labels_of_each_group() {
        let mut p = PerfCounters::default();
        p.add("nn_gemm a", 2.0, 10);
        p.add("nn_gemm b", 3.0, 5);
        p.add("nn_gemm b", 1.0, 0);
        p.add("nn_softmax a", 7.0, 1);
        let g = p.grouped(|l| l.split(' ').next().unwrap().to_string());
        assert_eq!(g.kernels.len(), 2);
        let gemm = &g.kernels["nn_gemm"];
        assert_eq!((gemm.calls, gemm.total_ns, gemm.items), (3, 6.0, 15));
        let sm = &g.kernels["nn_softmax"];
        assert_eq!((sm.calls, sm.total_ns, sm.items), (1, 7.0, 1));
    }
}
