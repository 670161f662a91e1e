//! `sago-fit --batch` end to end on tiny generated splits: a batch killed with SIGKILL at
//! random moments and rerun to completion holds every scene exactly once, with results equal
//! to an uninterrupted run's; corrupt scenes are reported and skipped with exit code 3; shards
//! partition the split, the emitted sbatch script runs each shard, and `sago-eval run` merges
//! them into one table.
//!
//! Bit-equal results need a deterministic device: the rasterizer's backward accumulates with
//! f32 atomics, whose order varies with lavapipe's worker threads, so these runs use one
//! (`LP_NUM_THREADS=1`; with more, PSNR differs between identical runs by ~1e-4 dB).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const FIT: &str = env!("CARGO_BIN_EXE_sago-fit");
const EVAL: &str = env!("CARGO_BIN_EXE_sago-eval");
/// Few iterations, tiny scenes: the whole file runs in well under a minute on lavapipe.
const FIT_ARGS: [&str; 4] = ["--iterations", "60", "--identity", "span"];

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sago-batch-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `n` small scenes in `dir/split` (6 views of 32×32, 600 points).
fn make_split(dir: &Path, n: u64) -> PathBuf {
    let split = dir.join("split");
    std::fs::create_dir_all(&split).unwrap();
    let cfg = sago_datasets::synth::SynthConfig {
        views: 6,
        width: 32,
        height: 32,
        points: 600,
        threads: 1,
        ..Default::default()
    };
    for i in 0..n {
        let scene = sago_datasets::synth::generate_scene(100 + i, &cfg);
        sago_datasets::write_scene(&split.join(format!("scene_{i:02}.sago")), &scene).unwrap();
    }
    split
}

fn batch(split: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(FIT);
    c.arg("--batch")
        .arg(split)
        .arg("--out")
        .arg(out)
        .args(FIT_ARGS)
        .args(extra)
        .env("LP_NUM_THREADS", "1");
    c
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Names of the scene folders (hidden temporary ones included, to catch leftovers).
fn scene_folders(run: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(run.join("scenes"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// The deterministic outputs of a scene: point cloud, curve and the scores of run.json.
fn results(dir: &Path) -> (Vec<u8>, String, Vec<serde_json::Value>) {
    let run = read_json(&dir.join("run.json"));
    let scores = [
        "psnr",
        "ssim",
        "fg_ari",
        "ari_a",
        "miou",
        "final_loss",
        "num_gaussians",
    ]
    .iter()
    .map(|k| run[*k].clone())
    .collect();
    (
        std::fs::read(dir.join("point_cloud.ply")).unwrap(),
        std::fs::read_to_string(dir.join("curve.csv")).unwrap(),
        scores,
    )
}

/// SplitMix64 for the kill moments.
fn next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[test]
fn killed_batch_resumes_to_the_uninterrupted_result() {
    let t0 = Instant::now();
    let dir = tmp_dir("kill");
    let split = make_split(&dir, 4);
    // A truncated container and one with a garbled section: reported, skipped.
    let good = std::fs::read(split.join("scene_00.sago")).unwrap();
    std::fs::write(
        split.join("scene_90_truncated.sago"),
        &good[..good.len() / 3],
    )
    .unwrap();
    let mut garbled = good.clone();
    let mid = garbled.len() / 2;
    for b in &mut garbled[mid..mid + 64] {
        *b ^= 0x5a;
    }
    std::fs::write(split.join("scene_91_garbled.sago"), &garbled).unwrap();

    // Uninterrupted reference.
    let reference = dir.join("reference");
    let o = batch(&split, &reference, &["--quiet"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(3),
        "some scenes failed: exit code 3\n{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("4 fitted") && stdout.contains("2 failed"),
        "{stdout}"
    );
    assert!(
        stdout.contains("scene_90_truncated") && stdout.contains("scene_91_garbled"),
        "{stdout}"
    );
    let t_ref = t0.elapsed();

    // Killed at random moments, then rerun to completion.
    let run = dir.join("killed");
    let mut seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    eprintln!("kill moments seed {seed}");
    let span_ms = t_ref.as_millis().max(1000) as u64;
    let mut kills = 0;
    for _ in 0..5 {
        let wait = 150 + next(&mut seed) % (span_ms / 3);
        let mut child = batch(&split, &run, &["--quiet"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(wait));
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap(); // SIGKILL
            kills += 1;
        }
        child.wait().unwrap();
        let done = std::fs::read_dir(run.join("scenes"))
            .map(|d| d.count())
            .unwrap_or(0);
        eprintln!("killed after {wait} ms; {done} scene folder(s)");
    }
    assert!(kills >= 3, "only {kills} runs were still going when killed");
    let o = batch(&split, &run, &["--json"]).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let last: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&o.stdout).lines().last().unwrap()).unwrap();
    assert_eq!(last["event"], "summary");
    assert_eq!(last["failed"].as_array().unwrap().len(), 2);

    // Every scene exactly once, no temporary folder left, results equal the reference's.
    let names = ["scene_00", "scene_01", "scene_02", "scene_03"];
    assert_eq!(scene_folders(&run), names);
    assert_eq!(scene_folders(&reference), names);
    let manifest = read_json(&run.join("manifest.json"));
    let entries = manifest["scenes"].as_array().unwrap();
    assert_eq!(entries.len(), 6);
    let mut listed: Vec<&str> = entries
        .iter()
        .map(|e| e["scene"].as_str().unwrap())
        .collect();
    listed.dedup();
    assert_eq!(listed.len(), 6, "a scene is listed twice: {listed:?}");
    for e in entries {
        let failed = e["scene"].as_str().unwrap().starts_with("scene_9");
        assert_eq!(e["status"], if failed { "failed" } else { "done" }, "{e}");
        if failed {
            assert!(
                e["error"].as_str().unwrap().contains("scene_9"),
                "error names the file: {e}"
            );
        }
    }
    for n in names {
        let (a, b) = (
            results(&run.join("scenes").join(n)),
            results(&reference.join("scenes").join(n)),
        );
        assert_eq!(a.2, b.2, "{n}: scores differ from the uninterrupted run");
        assert_eq!(a.1, b.1, "{n}: loss / PSNR curve differs");
        assert!(
            a.0 == b.0,
            "{n}: point cloud differs from the uninterrupted run"
        );
    }
    // Reports over the whole run.
    for f in [
        "report.md",
        "report.json",
        "perf.md",
        "perf.json",
        "plots/kernel_time.png",
        "plots/curves.png",
        "plots/fit_time_hist.png",
        "scenes/scene_00/perf.md",
        "scenes/scene_00/curves.png",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    let report = read_json(&run.join("report.json"));
    assert_eq!(report["finished"], 4);
    assert_eq!(report["failed"], 2);
    let perf = read_json(&run.join("perf.json"));
    assert!(perf["aggregate"]["kernels"]
        .as_array()
        .unwrap()
        .iter()
        .any(|k| k["kernel"] == "raster_fwd" || k["kernel"] == "raster_fwd_f16"));
    // A rerun of a finished batch fits nothing.
    let o = batch(&split, &run, &["--quiet"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("0 fitted") && stdout.contains("4 finished before"),
        "{stdout}"
    );
    // Another configuration in the same run folder is refused, naming the setting.
    let o = Command::new(FIT)
        .arg("--batch")
        .arg(&split)
        .arg("--out")
        .arg(&run)
        .args(["--iterations", "61", "--identity", "span"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("config.toml") && err.contains("iterations"),
        "{err}"
    );
    eprintln!("kill test took {:.1} s", t0.elapsed().as_secs_f64());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn shards_run_from_the_emitted_slurm_script_and_merge() {
    let dir = tmp_dir("shards");
    let split = make_split(&dir, 5);
    let run = dir.join("run");
    let script = dir.join("fit.sbatch");
    let o = batch(
        &split,
        &run,
        &[
            "--emit-slurm",
            script.to_str().unwrap(),
            "--shards",
            "3",
            "--sbatch=--time=0:10:00",
            "--no-plots",
        ],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&script).unwrap();
    for want in [
        "#!/bin/bash",
        "#SBATCH --array=0-2",
        "#SBATCH --time=0:10:00",
        "#SBATCH --output=",
        "SLURM_ARRAY_TASK_ID",
        "--shard \"$SHARD/3\"",
        "--batch",
        "--config",
    ] {
        assert!(text.contains(want), "script lacks {want}:\n{text}");
    }
    assert!(run.join("slurm").is_dir());
    let syntax = Command::new("bash")
        .arg("-n")
        .arg(&script)
        .status()
        .unwrap();
    assert!(syntax.success());
    // Outside Slurm the script refuses to guess a shard.
    let o = Command::new("bash")
        .arg(&script)
        .env_remove("SLURM_ARRAY_TASK_ID")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("sbatch"));
    // Each array task as Slurm would start it.
    for t in 0..3 {
        let o = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", t.to_string())
            .env("LP_NUM_THREADS", "1")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "task {t}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let m = read_json(&run.join(format!("manifest.shard-{t}-of-3.json")));
        let got: Vec<String> = m["scenes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["scene"].as_str().unwrap().to_string())
            .collect();
        let want: Vec<String> = (0..5)
            .filter(|k| k % 3 == t)
            .map(|k| format!("scene_{k:02}"))
            .collect();
        assert_eq!(got, want, "shard {t}");
    }
    assert_eq!(
        scene_folders(&run),
        (0..5).map(|k| format!("scene_{k:02}")).collect::<Vec<_>>()
    );
    // One table over all shards, from the shared run folder ...
    let o = Command::new(EVAL)
        .arg("run")
        .arg(&run)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(m["scenes"].as_array().unwrap().len(), 5);
    assert!(m["aggregate"]["psnr"]["mean"].as_f64().unwrap() > 10.0);
    // ... or from shards written to separate folders.
    let (a, b) = (dir.join("a"), dir.join("b"));
    for (out, shard) in [(&a, "0/2"), (&b, "1/2")] {
        let o = batch(&split, out, &["--shard", shard, "--quiet", "--no-plots"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let merged = dir.join("merged");
    let o = Command::new(EVAL)
        .arg("run")
        .arg(&a)
        .arg(&b)
        .arg("--out")
        .arg(&merged)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(m["scenes"].as_array().unwrap().len(), 5);
    assert!(merged.join("metrics.md").is_file());
    let o = Command::new(EVAL)
        .arg("run")
        .arg(&a)
        .arg(&a)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("appears twice"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_batch_requests_fail_clearly() {
    let dir = tmp_dir("bad");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let run = |args: &[&str]| {
        let o = Command::new(FIT).args(args).output().unwrap();
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = empty.to_str().unwrap();
    let out = dir.join("out");
    let out = out.to_str().unwrap();
    assert!(run(&["--batch", e, "--out", out]).contains("no scene containers"));
    // (clap's usage errors exit with 2)
    let o = Command::new(FIT)
        .args(["--batch", e, "--out", out, "--shard", "3/3"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("0 <= I < N"));
    assert!(run(&["--batch", e]).contains("--out"));
    assert!(run(&["--batch", e, "--out", out, "--concurrent", "0"]).contains("--concurrent"));
    let missing = dir.join("nope");
    assert!(run(&["--batch", missing.to_str().unwrap(), "--out", out]).contains("nope"));
    // A dataset root instead of a split gets a hint.
    std::fs::create_dir_all(dir.join("ds/train")).unwrap();
    assert!(run(&["--batch", dir.join("ds").to_str().unwrap(), "--out", out]).contains("train"));
    // A corrupt manifest is named with the problem.
    let split = make_split(&dir, 1);
    std::fs::create_dir_all(out).unwrap();
    std::fs::write(Path::new(out).join("manifest.json"), "{\"format\": 3}").unwrap();
    let e = run(&["--batch", split.to_str().unwrap(), "--out", out]);
    assert!(e.contains("manifest.json") && e.contains("format"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn concurrent_scenes_match_one_at_a_time() {
    let dir = tmp_dir("concurrent");
    let split = make_split(&dir, 3);
    let (one, two) = (dir.join("one"), dir.join("two"));
    for (out, n) in [(&one, "1"), (&two, "2")] {
        let o = batch(&split, out, &["--concurrent", n, "--quiet", "--no-plots"])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "--concurrent {n}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    for n in ["scene_00", "scene_01", "scene_02"] {
        let (a, b) = (
            results(&one.join("scenes").join(n)),
            results(&two.join("scenes").join(n)),
        );
        assert_eq!(a.2, b.2, "{n}: scores differ when fitted concurrently");
        assert!(
            a.0 == b.0,
            "{n}: point cloud differs when fitted concurrently"
        );
    }
    // Concurrent scenes share the device's counters: the run keeps their total.
    let perf = read_json(&two.join("perf.json"));
    assert!(perf["aggregate"]["total_ms"].as_f64().unwrap() > 0.0);
    assert!(perf["scenes"].as_object().unwrap().is_empty());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn ctrl_c_stops_the_batch_and_a_rerun_finishes_it() {
    use std::io::BufRead;
    let dir = tmp_dir("sigint");
    let split = make_split(&dir, 2);
    let run = dir.join("run");
    let mut child = batch(&split, &run, &["--json", "--no-plots"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    // The first progress event: a scene is being fitted.
    let first = lines
        .by_ref()
        .map(|l| l.unwrap())
        .find(|l| l.contains("\"progress\""));
    assert!(first.is_some(), "no progress event");
    // (the shell's own kill, so no kill binary is needed)
    let st = Command::new("sh")
        .args(["-c", &format!("kill -INT {}", child.id())])
        .status()
        .unwrap();
    assert!(st.success());
    let rest: Vec<String> = lines.map(|l| l.unwrap()).collect();
    let code = child.wait().unwrap().code();
    assert_eq!(code, Some(130), "interrupted: exit code 130; {rest:?}");
    let summary: serde_json::Value = serde_json::from_str(rest.last().unwrap()).unwrap();
    assert_eq!(summary["event"], "summary");
    assert_eq!(summary["interrupted"], true);
    assert!(summary["remaining"].as_u64().unwrap() >= 1);
    let o = batch(&split, &run, &["--quiet", "--no-plots"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(scene_folders(&run), ["scene_00", "scene_01"]);
    std::fs::remove_dir_all(&dir).ok();
}
