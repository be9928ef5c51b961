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
    /// Tenma's act latency and training step time, factorized encoder vs full attention, per
    /// profile and batch size; with a PyTorch eager reference of the same shapes if available.
    Policy {
        /// Profiles to measure, in order (repeat the flag).
        #[arg(long = "profile", default_values = ["quick", "paper"], value_parser = crate::profiles::PROFILES)]
        profiles: Vec<String>,
        /// Training batch sizes (repeat the flag).
        #[arg(long = "batch", default_values_t = [2])]
        batches: Vec<usize>,
        /// Timed repetitions (after one warm-up); the median is reported.
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// A python with torch for the PyTorch reference (else $TENMA_BENCH_PYTHON; else none).
        #[arg(long)]
        torch: Option<std::path::PathBuf>,
        /// Only `act` (no training step): minutes less at paper size.
        #[arg(long, conflicts_with = "batches")]
        act_only: bool,
    },
    /// Every policy as the profile's experiment trains it, side by side in one run: act
    /// latency and training-step time, each against Tenma's.
    Policies {
        #[arg(long, default_value = "quick", value_parser = crate::profiles::PROFILES)]
        profile: String,
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Only `act` (no training step): minutes less at paper size.
        #[arg(long)]
        act_only: bool,
    },
}

pub fn run(what: Bench) -> Result<()> {
    match what {
        Bench::Env { steps, size } => env(steps, size),
        Bench::Policy { profiles, batches, reps, torch, act_only } => crate::policy_bench::bench(
            &profiles,
            if act_only { &[] } else { &batches },
            reps,
            torch,
        ),
        Bench::Policies { profile, reps, act_only } => {
            crate::policy_bench::compare(&profile, reps, act_only)
        }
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

/// Wall time of `f`, in seconds per control step.
fn time_per_step(steps: usize, f: impl FnOnce() -> Result<()>) -> Result<f64> {
    let start = Instant::now();
    f()?;
    Ok(start.elapsed().as_secs_f64() / steps as f64)
}

fn env(steps: usize, size: usize) -> Result<()> {
    const REPS: usize = 5;
    let substeps = EnvConfig::default().substeps();
    let cameras = tasks::CAMERAS.len();
    let mut blind = Env::new(EnvConfig { cameras: vec![], ..EnvConfig::default() })?;
    let mut seeing = Env::new(EnvConfig::with_image_size(size))?;
    let episode = |env: &mut Env| -> Result<()> {
        env.reset(0)?;
        for t in 0..steps {
            let a = sway_action(env, t);
            env.step(&a)?;
        }
        Ok(())
    };
    // Interleave the measurements so that drift in machine load hits all of them alike.
    let mut blind_s = Vec::new();
    let mut seeing_s = Vec::new();
    let mut physics_s = Vec::new();
    let mut render_s = Vec::new();
    for _ in 0..REPS {
        blind_s.push(time_per_step(steps, || episode(&mut blind))?);
        seeing_s.push(time_per_step(steps, || episode(&mut seeing))?);
        // Raw cost: the same number of bare mj_step calls and camera renders, nothing else.
        physics_s.push(time_per_step(steps, || {
            for _ in 0..steps * substeps {
                seeing.sim_mut().step();
            }
            Ok(())
        })?);
        render_s.push(time_per_step(steps, || {
            for _ in 0..steps {
                seeing.render()?;
            }
            Ok(())
        })?);
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (blind_s, seeing_s, physics_s, render_s) =
        (median(blind_s), median(seeing_s), median(physics_s), median(render_s));
    let raw_s = physics_s + render_s;

    println!(
        "env benchmark: {steps} control steps x {REPS} interleaved repetitions (medians), {substeps} physics steps per control step, {cameras} cameras at {size}x{size}"
    );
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
    println!("env.step (4 cameras) / raw cost: {:.2}x", seeing_s / raw_s);
    println!("env.step (no rendering) / raw physics: {:.2}x", blind_s / physics_s);
    Ok(())
}
