//! Resident memory over a pass through many scenes with `SceneStream`.
//!
//! `stream_rss DIR [N]`: streams DIR/train/*.sago of a dataset; if DIR holds no dataset yet, it
//! first writes N (default 200) copies of one generated 60-view 128×128 scene there. Prints
//! VmRSS every 20 scenes and the peak (VmHWM).
use std::path::Path;

use sago_datasets::dataset::{Dataset, DatasetMeta, Split};

fn status(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|x| x.parse().ok())
        .unwrap_or(0)
}

fn main() -> Result<(), sago_datasets::Error> {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(args.get(1).map_or("stream-rss-data", |s| s.as_str()));
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(200);
    if !dir.join("dataset.json").exists() {
        let cfg = sago_datasets::synth::SynthConfig::default();
        let mut scene = sago_datasets::synth::generate_scene(1, &cfg);
        std::fs::create_dir_all(dir.join("train")).map_err(|e| sago_datasets::Error::Io {
            path: dir.into(),
            op: "mkdir",
            source: e,
        })?;
        for i in 0..n {
            scene.name = format!("train_{i:05}");
            sago_datasets::write_scene(
                &dir.join("train").join(format!("{}.sago", scene.name)),
                &scene,
            )?;
        }
        DatasetMeta::new(
            sago_datasets::synth::class_names(),
            cfg.width,
            cfg.height,
            serde_json::json!({}),
        )
        .write(dir)?;
    }
    let ds = Dataset::open(dir)?;
    let total: u64 = ds
        .train
        .iter()
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum();
    println!(
        "{} scenes, {:.1} MiB in all; RSS before: {} KiB",
        ds.train.len(),
        total as f64 / 1048576.0,
        status("VmRSS:")
    );
    let t = std::time::Instant::now();
    // Staging: copy every view into a reusable upload-sized buffer, as a fitter would.
    let stream = ds.stream(Split::Train, |f| {
        let mut staging = vec![0u8; f.image(0).len()];
        let mut sum = 0u64;
        for v in 0..f.num_views() {
            staging.copy_from_slice(f.image(v));
            sum += staging[0] as u64;
        }
        sum
    });
    let mut count = 0;
    for item in stream {
        let item = item?;
        count += 1;
        std::hint::black_box(item.staged);
        if count % 20 == 0 {
            println!("after {count:4} scenes: VmRSS {} KiB", status("VmRSS:"));
        }
    }
    println!(
        "{count} scenes in {:.2} s; peak RSS (VmHWM) {} KiB; one scene file is {:.1} MiB",
        t.elapsed().as_secs_f64(),
        status("VmHWM:"),
        total as f64 / count.max(1) as f64 / 1048576.0
    );
    Ok(())
}
