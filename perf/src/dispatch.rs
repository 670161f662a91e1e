//! `sago-bench dispatch`: the fixed cost of one dispatch. A program of `n` element-wise
//! dispatches (`elements` wide, one workgroup by default) runs as a dependent chain (each reads the last one's output, so
//! a barrier sits between every two) and as independent dispatches (distinct outputs, no
//! barriers); the wall-clock time per dispatch is set beside the device time between each
//! dispatch's own timestamps, so what a driver spends outside the kernels shows.

use std::time::Instant;

use sago_engine::nn::{Act, Gather, Graph};
use sago_engine::Context;
use serde_json::json;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

struct Row {
    name: &'static str,
    wall_us: f64,
    device_us: f64,
}

fn measure(ctx: &Context, n: usize, elements: usize, chain: bool, reps: usize) -> Res<Row> {
    let mut g = Graph::new(ctx)?;
    let x = g.input("bench.dispatch.x", &[elements], &vec![1.0; elements])?;
    let outs: Vec<_> = (0..if chain { 2 } else { n })
        .map(|i| g.tensor(&format!("bench.dispatch.y{i}"), &[elements]))
        .collect::<Result<_, _>>()?;
    for i in 0..n {
        // Chained: y[i % 2] = y[(i + 1) % 2] + 1 (read after write every time).
        let (src, dst) = match (chain, i) {
            (true, 0) => (&x, &outs[0]),
            (true, _) => (&outs[(i + 1) % 2], &outs[i % 2]),
            (false, _) => (&x, &outs[i]),
        };
        g.eltwise(
            "bench.dispatch",
            elements,
            (src, Gather::identity(), 1.0),
            Some((&x, Gather::identity(), 1.0)),
            Act::None,
            dst,
            0,
        )?;
    }
    let last = &outs[if chain { (n + 1) % 2 } else { n - 1 }];
    let rb = g.rec.read_back(&last.buf.slice(0..4 * elements as u64));
    let prog = ctx.build(&g.rec)?;
    ctx.run(&prog)?;
    let (mut wall, mut dev) = (vec![], vec![]);
    for _ in 0..reps {
        let t = Instant::now();
        ctx.run(&prog)?;
        wall.push(t.elapsed().as_secs_f64() * 1e6 / n as f64);
        dev.push(prog.last_gpu_ns() * 1e-3 / n as f64);
    }
    let got: Vec<f32> = bytemuck::pod_collect_to_vec(&prog.read(rb)?);
    let want = if chain { (n + 1) as f32 } else { 2.0 };
    if let Some(v) = got.iter().find(|&&v| v != want) {
        let mode = if chain { "chain" } else { "independent run" };
        return Err(format!("dispatch {mode} of {n}: got {v}, want {want}").into());
    }
    wall.sort_by(f64::total_cmp);
    dev.sort_by(f64::total_cmp);
    Ok(Row {
        name: if chain {
            "chained (barriers)"
        } else {
            "independent"
        },
        wall_us: wall[reps / 2],
        device_us: dev[reps / 2],
    })
}

pub fn run(n: usize, elements: usize, reps: usize, as_json: bool) -> Res<()> {
    let ctx = Context::new()?;
    let device = format!("{} ({})", ctx.info().name, ctx.info().driver);
    let n = n.max(2);
    let rows = [
        measure(&ctx, n, elements, true, reps)?,
        measure(&ctx, n, elements, false, reps)?,
    ];
    ctx.close()?;
    if as_json {
        let r: Vec<_> = rows
            .iter()
            .map(|r| json!({"mode": r.name, "wall_us": r.wall_us, "device_us": r.device_us}))
            .collect();
        println!(
            "{}",
            json!({"bench": "dispatch", "device": device, "dispatches": n, "elements": elements, "rows": r})
        );
    } else {
        println!(
            "dispatch cost on {device}: {n} dispatches of {elements} elements, median of {reps}"
        );
        for r in &rows {
            println!(
                "  {:<20} {:>8.1} us wall, {:>8.1} us between its timestamps, {:>8.1} us outside",
                r.name,
                r.wall_us,
                r.device_us,
                r.wall_us - r.device_us
            );
        }
    }
    Ok(())
}
