//! `tenma bench ...`: throughput benchmarks that report ratios measured in the same run.

use std::time::Instant;

use anyhow::Result;
use clap::Subcommand;
use tasks::{Env, EnvConfig};

#[derive(Subcommand)]
pub enum Bench {
    /// Env steps/s with and without rendering the four cameras, against the raw cost.
    Env {
        /// Control steps per measurement.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        #[arg(long, default_value_t = 96)]
        size: usize,
    },
}

pub fn run(what: Bench) -> Result<()> {
    match what {
        Bench::Env { steps, size } => env(steps, size),
    }
}

/// Holds the home pose with a small sinusoidal sway so the IK and servos do real work.
fn sway_action(env: &Env, t: usize) -> Vec<f32> {
    let home = env.proprio();
    let per_arm = tasks::layout::PROPRIO_PER_ARM;
    let mut a = Vec::with_capacity(20);
    for arm in 0..2 {
        let p = &home[arm * per_arm..(arm + 1) * per_arm];
        let phase = t as f32 * 0.2;
        a.extend([p[13] + 0.05 * phase.sin(), p[14] + 0.05 * phase.cos(), p[15]]);
        a.extend(&p[16..22]);
        a.push(1.0);
    }
    a
}

fn env(steps: usize, size: usize) -> Result<()> {
    let substeps = EnvConfig::default().substeps();
    let cameras = tasks::CAMERAS.len();

    let mut blind = Env::new(EnvConfig { cameras: vec![], ..EnvConfig::default() })?;
    blind.reset(0)?;
    let start = Instant::now();
    for t in 0..steps {
        let a = sway_action(&blind, t);
        blind.step(&a)?;
    }
    let blind_s = start.elapsed().as_secs_f64() / steps as f64;

    let mut seeing = Env::new(EnvConfig { image_width: size, image_height: size, ..EnvConfig::default() })?;
    seeing.reset(0)?;
    let start = Instant::now();
    for t in 0..steps {
        let a = sway_action(&seeing, t);
        seeing.step(&a)?;
    }
    let seeing_s = start.elapsed().as_secs_f64() / steps as f64;

    // Raw cost: the same number of bare mj_step calls and camera renders, without IK or copies.
    let start = Instant::now();
    for _ in 0..steps * substeps {
        seeing.sim_mut().step();
    }
    let physics_s = start.elapsed().as_secs_f64() / steps as f64;
    let start = Instant::now();
    for _ in 0..steps {
        seeing.render()?;
    }
    let render_s = start.elapsed().as_secs_f64() / steps as f64;
    let raw_s = physics_s + render_s;

    println!("env benchmark: {steps} control steps, {substeps} physics steps each, {cameras} cameras at {size}x{size}");
    println!("| measurement | ms / control step | control steps/s |");
    println!("|---|---|---|");
    let row = |name: &str, s: f64| println!("| {name} | {:.2} | {:.1} |", s * 1e3, 1.0 / s);
    row("env.step, no rendering", blind_s);
    row("env.step, 4 cameras", seeing_s);
    row(&format!("raw: {substeps} x mj_step"), physics_s);
    row(&format!("raw: {cameras} camera renders"), render_s);
    row("raw total (physics + renders)", raw_s);
    println!("physics steps/s (raw mj_step): {:.0}", substeps as f64 / physics_s);
    println!("ms per camera image: {:.2}", render_s * 1e3 / cameras as f64);
    println!("overhead of env.step over raw cost (4 cameras): {:.2}x", seeing_s / raw_s);
    println!("overhead of env.step over raw physics (no rendering): {:.2}x", blind_s / physics_s);
    Ok(())
}
