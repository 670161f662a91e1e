//! The scene stream: order, errors in place, early drop, and resident memory that stays flat
//! over a pass through many scenes (Linux: VmRSS from /proc/self/status).

mod common;

use common::temp_dir;
use sago_datasets::stream::SceneStream;
use sago_datasets::synth::{self, SynthConfig};
use sago_datasets::{write_scene, ReadOptions};

fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[test]
fn stream_is_ordered_reports_errors_in_place_and_keeps_memory_flat() {
    let dir = temp_dir("stream");
    let cfg = SynthConfig {
        views: 60,
        width: 64,
        height: 64,
        supersample: 1,
        points: 100,
        ..SynthConfig::default()
    };
    let mut scene = synth::generate_scene(11, &cfg);
    let n = 24;
    let mut paths = Vec::new();
    for i in 0..n {
        scene.name = format!("s{i:03}");
        let p = dir.join(format!("s{i:03}.sago"));
        write_scene(&p, &scene).unwrap();
        paths.push(p);
    }
    let file_len = std::fs::metadata(&paths[0]).unwrap().len();
    // Scene 5 is corrupted: it yields an error in its place.
    let mut bytes = std::fs::read(&paths[5]).unwrap();
    bytes[20_000] ^= 0xff;
    std::fs::write(&paths[5], bytes).unwrap();

    let base = rss_kib();
    let mut peak = 0u64;
    let mut seen = Vec::new();
    let stream = SceneStream::new(paths.clone(), ReadOptions::default(), |f| {
        // "Staging": touch every image byte on the worker thread.
        f.images().iter().map(|&b| b as u64).sum::<u64>()
    });
    assert_eq!(stream.len(), n);
    for item in stream {
        match item {
            Ok(it) => {
                assert_eq!(it.scene.name(), format!("s{:03}", it.index));
                assert_eq!(it.staged, f_sum(it.scene.images()));
                seen.push(it.index);
            }
            Err(e) => {
                assert!(
                    e.to_string().contains("s005.sago") && e.to_string().contains("checksum"),
                    "{e}"
                );
                seen.push(usize::MAX);
            }
        }
        if let Some(r) = rss_kib() {
            peak = peak.max(r);
        }
    }
    let expected: Vec<usize> = (0..n)
        .map(|i| if i == 5 { usize::MAX } else { i })
        .collect();
    assert_eq!(seen, expected);
    if let Some(b) = base {
        let growth = peak.saturating_sub(b) * 1024;
        eprintln!("stream: {n} scenes of {file_len} bytes, RSS growth {growth} bytes");
        // Holding every scene would grow RSS by n × file_len; the stream holds two at a time.
        assert!(
            growth < 4 * file_len,
            "RSS grew by {growth} bytes for scenes of {file_len} bytes"
        );
    } else {
        eprintln!("stream: /proc/self/status unavailable, RSS not checked");
    }

    // Dropping a stream early stops its worker (the test would hang otherwise).
    let mut early = SceneStream::open(paths.clone());
    assert!(early.next().unwrap().is_ok());
    drop(early);
}

fn f_sum(b: &[u8]) -> u64 {
    b.iter().map(|&x| x as u64).sum()
}
