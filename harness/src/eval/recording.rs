//! Rerun recordings (`.rrd`) of failed eval episodes, for `just replay`.
//!
//! An episode is traced in memory as it runs and written only if it fails. On the `step`
//! timeline: every camera (JPEG), proprio and actions as one scalar series per element, each
//! predicted chunk as a 3-D end-effector path per arm, a text marker when a stage is first
//! reached, and at the end the failure reason. The file is written under a temporary name and
//! renamed once Rerun has flushed it, so a kill never leaves a footer-less recording behind.

use std::path::Path;

use anyhow::{Context, Result};
use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{EncodedImage, LineStrips3D, Scalars, TextLog};
use re_sdk_types::components::MediaType;
use tasks::layout::{self, ActionMode};
use tasks::{Image, TimeStep};

/// What an episode did, step by step.
#[derive(Default)]
pub struct Trace {
    steps: Vec<TracedStep>,
    /// (step, predicted chunk in raw actions)
    plans: Vec<(usize, Vec<Vec<f32>>)>,
    /// (step, stage name) when a stage was first reached
    stages: Vec<(usize, &'static str)>,
}

struct TracedStep {
    images: Vec<Image>,
    proprio: Vec<f32>,
    action: Vec<f32>,
}

impl Trace {
    /// Records the observation of `ts` and the action taken from it.
    pub fn step(&mut self, ts: &TimeStep, action: &[f32]) {
        self.steps.push(TracedStep {
            images: ts.observation.images.clone(),
            proprio: ts.observation.proprio.clone(),
            action: action.to_vec(),
        });
    }

    pub fn plan(&mut self, chunk: Vec<Vec<f32>>) {
        self.plans.push((self.steps.len(), chunk));
    }

    pub fn stage(&mut self, name: &'static str) {
        self.stages.push((self.steps.len(), name));
    }

    /// The raw action taken at every step.
    pub fn actions(&self) -> Vec<Vec<f32>> {
        self.steps.iter().map(|s| s.action.clone()).collect()
    }

    /// The proprio observed at every step.
    pub fn proprio(&self) -> Vec<Vec<f32>> {
        self.steps.iter().map(|s| s.proprio.clone()).collect()
    }

    /// (step, chunk) of every replan.
    pub fn plans(&self) -> &[(usize, Vec<Vec<f32>>)] {
        &self.plans
    }
}

/// What the recording says about the episode.
pub struct Summary<'a> {
    pub title: String,
    pub cameras: &'a [String],
    pub failure: String,
}

/// Writes `trace` to `path` (atomically: a temporary file, then a rename).
pub fn write(path: &Path, trace: &Trace, summary: &Summary) -> Result<()> {
    let tmp = path.with_extension("rrd.tmp");
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let rec = RecordingStreamBuilder::new("tenma-eval")
        .recording_name(summary.title.clone())
        .save(&tmp)
        .with_context(|| format!("creating {}", tmp.display()))?;
    let logged = log(&rec, trace, summary);
    // Flush even when logging failed, so whatever was written has a footer.
    rec.flush_blocking().with_context(|| format!("flushing {}", tmp.display()))?;
    drop(rec);
    logged.with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

fn log(rec: &RecordingStream, trace: &Trace, summary: &Summary) -> Result<()> {
    let proprio_names = layout::proprio_spec().element_names;
    let action_names = layout::action_spec(ActionMode::EndEffector).element_names;
    rec.log_static("episode", &TextLog::new(summary.title.clone()))?;
    for (step, s) in trace.steps.iter().enumerate() {
        rec.set_time_sequence("step", step as i64);
        for (name, img) in summary.cameras.iter().zip(&s.images) {
            rec.log(
                format!("cameras/{name}"),
                &EncodedImage::from_file_contents(jpeg(img)?).with_media_type(MediaType::jpeg()),
            )?;
        }
        for (name, &v) in proprio_names.iter().zip(&s.proprio) {
            rec.log(format!("proprio/{name}"), &Scalars::single(v as f64))?;
        }
        for (name, &v) in action_names.iter().zip(&s.action) {
            rec.log(format!("action/{name}"), &Scalars::single(v as f64))?;
        }
    }
    let per_arm = ActionMode::EndEffector.per_arm();
    for (step, chunk) in &trace.plans {
        rec.set_time_sequence("step", *step as i64);
        for (arm, side) in ["left", "right"].iter().enumerate() {
            let path: Vec<[f32; 3]> = chunk
                .iter()
                .map(|a| [a[arm * per_arm], a[arm * per_arm + 1], a[arm * per_arm + 2]])
                .collect();
            rec.log(format!("world/plan/{side}"), &LineStrips3D::new([path]))?;
        }
    }
    for (step, name) in &trace.stages {
        rec.set_time_sequence("step", *step as i64);
        rec.log("stages", &TextLog::new(format!("reached {name}")))?;
    }
    rec.set_time_sequence("step", trace.steps.len() as i64);
    rec.log("failure", &TextLog::new(summary.failure.clone()).with_level("ERROR"))?;
    Ok(())
}

fn jpeg(img: &Image) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 85).encode(
        &img.rgb,
        img.width as u16,
        img.height as u16,
        jpeg_encoder::ColorType::Rgb,
    )?;
    Ok(out)
}
