//! `tenma train`: demonstrations -> windows -> one multi-task policy, checkpointed and
//! resumable (see `trainer` for the loop, `checkpoint` for what is on disk).

pub mod augment;
pub mod checkpoint;
pub mod dataset;
pub mod embodiment;
pub mod fit;
pub mod image_augment;
pub mod language;
pub mod trainer;

use std::path::Path;

use anyhow::{Context, Result};

use crate::experiment::Experiment;

/// The CLI entry: trains `policy` of `exp` (its `[pretraining]` stage for `Stage::Pretrain`)
/// and prints where it went.
pub fn run(
    mut exp: Experiment,
    policy: &str,
    demos: &Path,
    out: &Path,
    steps: Option<usize>,
    stage: trainer::Stage,
) -> Result<()> {
    if let trainer::Stage::Pretrain = stage {
        exp = exp.pretraining_stage().with_context(|| {
            format!("{}: --pretrain needs a [pretraining] table", exp.path.display())
        })?;
    }
    let profile = &exp.profile;
    let outcome = trainer::train(&exp, policy, demos, out, steps, stage)?;
    let done = outcome.steps - outcome.start_step;
    let (first, last) = (outcome.log.first(), outcome.log.last());
    println!(
        "train {policy} ({profile}): steps {}..{} in {:.1} s ({:.2} steps/s); loss {} -> {}; final weights (EMA) in {}",
        outcome.start_step,
        outcome.steps,
        outcome.loop_seconds,
        done as f64 / outcome.loop_seconds.max(1e-9),
        first.map_or("-".into(), |r| format!("{:.4}", r.loss)),
        last.map_or("-".into(), |r| format!("{:.4}", r.loss)),
        outcome.final_dir.display()
    );
    println!(
        "  fit: sampled chunks vs demonstrated ones on {} training windows, MSE {:.4} in standardized units (predicting zeros: {:.4})",
        fit::WINDOWS,
        outcome.fit.mse,
        outcome.fit.zero_mse
    );
    Ok(())
}
