//! Generates one synthetic scene and writes its contact sheet: `synth_preview OUT.png [SEED]`.
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).map_or("preview.png", |s| s.as_str());
    let seed = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let cfg = sago_datasets::synth::SynthConfig::default();
    let t = std::time::Instant::now();
    let scene = sago_datasets::synth::generate_scene(seed, &cfg);
    eprintln!(
        "generated in {:.2?}: {} objects",
        t.elapsed(),
        scene.instance_classes.len()
    );
    sago_datasets::synth::write_preview(std::path::Path::new(out), &scene, 8).unwrap();
}
