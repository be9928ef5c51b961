//! Training windows over recorded episodes: h observations ending at step t (clamped at the
//! episode start), the n actions from t (padded past the end, with a mask) and the h - 1 actions
//! before t (clamped at the start, with a mask), standardized with statistics computed over the
//! whole dataset.
//!
//! Images stay as recorded (RGB8) and are converted to [3, H, W] f32 in [0, 1] per batch, so a
//! dataset costs its raw size in memory; the small proprio and action vectors are standardized
//! once at load.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use policies::policy::{ActionHistory, Batch, Camera, ObsWindow};
use policies::standardizer::{EmbodimentStats, NUM_SLOTS, Standardizer, StatsScope};
use rand::Rng;
use rayon::prelude::*;
use tasks::pretraining::PretrainingTask;
use tasks::task::{TaskName, Variant};
use tasks::{EpisodeRecord, Image};

use super::embodiment::{self, EMBODIMENT};
use super::features::FeatureCache;
use super::language::PromptEncoder;
use crate::dataset::read_episode;

/// Frame indices of one window.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// The h observation frames, oldest first; before the episode start frame 0 repeats.
    pub obs: Vec<usize>,
    /// The n action frames; past the end the last action repeats, and `pad` is 0 there.
    pub actions: Vec<usize>,
    /// 1 for real action steps, 0 for padding.
    pub pad: Vec<f32>,
    /// The action frames of the h - 1 earlier observations, t-h+1..t-1 (the frames of `obs`
    /// but the last); before the episode start frame 0 repeats, and `history_pad` is 0 there.
    pub history: Vec<usize>,
    pub history_pad: Vec<f32>,
}

/// The window ending at observation `t` of an episode of `len` frames.
pub fn window(len: usize, t: usize, h: usize, n: usize) -> Window {
    assert!(t < len, "window at {t} of a {len}-frame episode");
    let obs: Vec<usize> = (0..h).map(|i| (t + i + 1).saturating_sub(h)).collect();
    let (actions, pad) =
        (t..t + n).map(|k| if k < len { (k, 1.0) } else { (len - 1, 0.0) }).unzip();
    let (history, history_pad) =
        (0..h - 1).map(|i| (obs[i], if t + i + 1 >= h { 1.0 } else { 0.0 })).unzip();
    Window { obs, actions, pad, history, history_pad }
}

/// Every `*.mcap` episode in `dir`, read in parallel, in file-name order.
fn read_dir_episodes(dir: &Path) -> Result<Vec<(PathBuf, EpisodeRecord)>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading demos folder {}", dir.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()
        .with_context(|| format!("listing {}", dir.display()))?;
    files.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    files.sort();
    files.par_iter().map(|p| read_episode(p).map(|r| (p.clone(), r))).collect()
}

/// An RGB8 image (HWC) as the policies take it: CHW f32 in [0, 1], written into `dst`.
pub fn to_chw(img: &Image, dst: &mut [f32]) {
    let plane = img.width * img.height;
    for (p, px) in img.rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            dst[c * plane + p] = px[c] as f32 / 255.0;
        }
    }
}

/// A task of the main robot or of the pretraining corpus. Main tasks order first, in
/// `TaskName` order, so a main dataset draws its tasks as it always has.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum TaskId {
    Main(TaskName),
    Pretraining(PretrainingTask),
}

impl TaskId {
    pub fn parse(name: &str) -> Option<Self> {
        TaskName::parse(name)
            .map(TaskId::Main)
            .or_else(|| PretrainingTask::parse(name).map(TaskId::Pretraining))
    }

    pub fn name(self) -> &'static str {
        match self {
            TaskId::Main(t) => t.name(),
            TaskId::Pretraining(t) => t.name(),
        }
    }

    fn prompts(self) -> [&'static str; 10] {
        match self {
            TaskId::Main(t) => t.create().prompts(),
            TaskId::Pretraining(t) => t.prompts(),
        }
    }
}

/// One episode as training holds it.
struct Episode {
    /// As its MCAP file is named: `<task>_<variant>_<seed>` on the main robot,
    /// `<task>_<embodiment>_<seed>` in the pretraining corpus.
    id: String,
    task: TaskId,
    /// Index into `Dataset::embodiments`.
    embodiment: usize,
    /// The task's ten paraphrases, one drawn per window.
    prompts: [&'static str; 10],
    /// `images[frame][camera]`, as recorded.
    images: Vec<Vec<Image>>,
    /// Standardized [NUM_SLOTS] vectors per frame.
    proprio: Vec<Vec<f32>>,
    action: Vec<Vec<f32>>,
    /// Frozen-encoder tokens [frames, cameras, N, D] (f16), once attached: batches carry these
    /// instead of pixels.
    tokens: Option<Tensor>,
}

/// Which window, and which of its task's paraphrases is its prompt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub window: usize,
    pub prompt: usize,
}

/// The windows of one task on one embodiment.
struct Group {
    embodiment: usize,
    task: TaskId,
    /// Indices into `Dataset::windows`.
    windows: Vec<usize>,
    /// The same, only the windows at an episode's first frame.
    starts: Vec<usize>,
    /// Relative sampling weight among its embodiment's groups.
    weight: f64,
}

/// An embodiment present in the dataset.
struct EmbodimentInfo {
    id: String,
    /// Its number for per-embodiment layers (`embodiment::index`).
    number: usize,
    cameras: usize,
}

pub struct Dataset {
    episodes: Vec<Episode>,
    /// (episode, t) of every window.
    windows: Vec<(usize, usize)>,
    /// In id order; one for the main tasks, several in the pretraining corpus.
    embodiments: Vec<EmbodimentInfo>,
    /// One per (embodiment, task) present, in that order.
    groups: Vec<Group>,
    /// Per embodiment, the indices of its groups.
    groups_of: Vec<Vec<usize>>,
    /// Whether group weights were set (`with_task_weights`); if not, groups are drawn alike.
    weighted: bool,
    standardizer: Standardizer,
    /// Width and height of every image.
    image_size: (usize, usize),
}

impl Dataset {
    /// Reads every `*.mcap` in `dir`, keeping the in-distribution episodes of each task in
    /// `seeds` whose seed is in that task's range (`DemosConfig::seeds_of`: what `tenma demos
    /// --seed-start --episodes` recorded; failed expert episodes were not kept, so a task may
    /// have fewer).
    /// `scope`: whose statistics scale the episodes (`[train] stats_scope`).
    pub fn load(
        dir: &Path,
        seeds: &BTreeMap<TaskName, Range<u64>>,
        scope: StatsScope,
    ) -> Result<Self> {
        let mut records = read_dir_episodes(dir)?;
        records.retain(|(_, r)| {
            r.meta.variant == Variant::InDistribution.name()
                && TaskName::parse(&r.meta.task)
                    .and_then(|t| seeds.get(&t))
                    .is_some_and(|s| s.contains(&r.meta.seed))
        });
        records.sort_by(|(_, a), (_, b)| {
            (&a.meta.task, a.meta.seed).cmp(&(&b.meta.task, b.meta.seed))
        });
        let mut kept: BTreeMap<TaskName, u64> = BTreeMap::new();
        records.iter().for_each(|(_, r)| {
            *kept.entry(TaskName::parse(&r.meta.task).expect("filtered")).or_default() += 1
        });
        for (&task, seeds) in seeds {
            let wanted = seeds.end - seeds.start;
            match kept.get(&task).copied().unwrap_or(0) {
                0 => bail!(
                    "{}: no in_distribution episodes of task {} with seeds {seeds:?}",
                    dir.display(),
                    task.name()
                ),
                k if k < wanted => {
                    tracing::warn!(
                        "{}: {k} episodes of {} with seeds {seeds:?} (the config asks for {wanted})",
                        dir.display(),
                        task.name()
                    )
                }
                _ => {}
            }
        }
        let (paths, records): (Vec<_>, Vec<_>) = records.into_iter().unzip();
        Self::from_records(records, scope)
            .with_context(|| format!("demos in {} ({} files)", dir.display(), paths.len()))
    }

    /// Reads the pretraining corpus in `dir` (`tenma pretraining-demos`): every episode of a
    /// pretraining task whose seed is in `seeds`, on whichever embodiments recorded it.
    pub fn load_corpus(dir: &Path, seeds: Range<u64>) -> Result<Self> {
        let mut records = read_dir_episodes(dir)?;
        records.retain(|(_, r)| {
            seeds.contains(&r.meta.seed) && PretrainingTask::parse(&r.meta.task).is_some()
        });
        if records.is_empty() {
            bail!(
                "{}: no pretraining episodes with seeds {seeds:?} (record them with `tenma pretraining-demos`)",
                dir.display()
            );
        }
        let (paths, records): (Vec<_>, Vec<_>) = records.into_iter().unzip();
        // Per embodiment: the corpus is where one embodiment's several tasks share a scale.
        Self::from_records(records, StatsScope::Embodiment).with_context(|| {
            format!("pretraining corpus in {} ({} files)", dir.display(), paths.len())
        })
    }

    /// Builds the dataset and fits the standardizer's statistics over all its frames, per
    /// embodiment or per (embodiment, task) as `scope` says.
    pub fn from_records(records: Vec<EpisodeRecord>, scope: StatsScope) -> Result<Self> {
        let Some(first) = records.first().and_then(|r| r.frames.first()) else {
            bail!("no frames to train on");
        };
        let image_size = first
            .images
            .first()
            .map(|i| (i.width, i.height))
            .context("episodes have no camera images")?;
        let mut by_embodiment: BTreeMap<&str, Vec<&EpisodeRecord>> = BTreeMap::new();
        for r in &records {
            let m = &r.meta;
            let name = format!("{} on {} seed {}", m.task, m.embodiment, m.seed);
            TaskId::parse(&m.task).with_context(|| format!("{name}: unknown task"))?;
            if r.frames.is_empty() {
                bail!("{name}: no frames");
            }
            let cameras = by_embodiment
                .get(m.embodiment.as_str())
                .map_or(r.frames[0].images.len(), |e| e[0].frames[0].images.len());
            for (k, f) in r.frames.iter().enumerate() {
                if f.images.len() != cameras
                    || f.images.iter().any(|i| (i.width, i.height) != image_size)
                {
                    bail!(
                        "{name} frame {k}: expected {cameras} cameras of {}x{} like the first episode",
                        image_size.0,
                        image_size.1
                    );
                }
            }
            by_embodiment.entry(m.embodiment.as_str()).or_default().push(r);
        }
        let mut standardizer = Standardizer::new(scope);
        let mut embodiments = Vec::new();
        for (id, recs) in &by_embodiment {
            let layout = embodiment::layout_of(&recs[0].meta)
                .with_context(|| format!("{} seed {}", recs[0].meta.task, recs[0].meta.seed))?;
            for r in recs {
                if r.meta.proprio_names != recs[0].meta.proprio_names
                    || r.meta.action_names != recs[0].meta.action_names
                {
                    bail!(
                        "{} seed {} on {id}: its layout differs from that embodiment's other episodes",
                        r.meta.task,
                        r.meta.seed
                    );
                }
            }
            let mut groups: BTreeMap<String, Vec<&EpisodeRecord>> = BTreeMap::new();
            recs.iter().for_each(|r| {
                groups.entry(standardizer.key(id, &r.meta.task)).or_default().push(r)
            });
            for (key, group) in &groups {
                let frames = || group.iter().flat_map(|r| &r.frames);
                standardizer.fit(
                    key,
                    layout.clone(),
                    frames().map(|f| f.proprio.as_slice()),
                    frames().map(|f| f.action.as_slice()),
                )?;
            }
            embodiments.push(EmbodimentInfo {
                id: id.to_string(),
                number: embodiment::index(id)?,
                cameras: recs[0].frames[0].images.len(),
            });
        }
        let index_of = |id: &str| {
            embodiments.iter().position(|e| e.id == id).expect("every embodiment listed")
        };
        let episodes = records
            .into_iter()
            .map(|r| {
                let task = TaskId::parse(&r.meta.task).expect("checked above");
                let e = index_of(&r.meta.embodiment);
                let stats = standardizer.for_task(&r.meta.embodiment, &r.meta.task)?;
                let id = match task {
                    TaskId::Main(_) => {
                        format!("{}_{}_{:06}", r.meta.task, r.meta.variant, r.meta.seed)
                    }
                    TaskId::Pretraining(_) => {
                        format!("{}_{}_{:06}", r.meta.task, r.meta.embodiment, r.meta.seed)
                    }
                };
                let (mut images, mut proprio, mut action) = (vec![], vec![], vec![]);
                for f in r.frames {
                    proprio.push(stats.state.standardize(&f.proprio)?);
                    action.push(stats.action.standardize(&f.action)?);
                    images.push(f.images);
                }
                Ok(Episode {
                    id,
                    task,
                    embodiment: e,
                    prompts: task.prompts(),
                    images,
                    proprio,
                    action,
                    tokens: None,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let windows: Vec<(usize, usize)> = episodes
            .iter()
            .enumerate()
            .flat_map(|(e, ep)| (0..ep.images.len()).map(move |t| (e, t)))
            .collect();
        let mut lists: BTreeMap<(usize, TaskId), (Vec<usize>, Vec<usize>)> = BTreeMap::new();
        for (w, &(e, t)) in windows.iter().enumerate() {
            let (all, starts) =
                lists.entry((episodes[e].embodiment, episodes[e].task)).or_default();
            all.push(w);
            if t == 0 {
                starts.push(w);
            }
        }
        let groups: Vec<Group> = lists
            .into_iter()
            .map(|((embodiment, task), (windows, starts))| Group {
                embodiment,
                task,
                windows,
                starts,
                weight: 1.0,
            })
            .collect();
        let groups_of = (0..embodiments.len())
            .map(|e| (0..groups.len()).filter(|&g| groups[g].embodiment == e).collect())
            .collect();
        Ok(Self {
            episodes,
            windows,
            embodiments,
            groups,
            groups_of,
            weighted: false,
            standardizer,
            image_size,
        })
    }

    /// Draws tasks in proportion to `weights` (`[train] task_weights`; a task not named weighs
    /// 1) instead of alike. Empty weights keep the draws as they were.
    pub fn with_task_weights(mut self, weights: &BTreeMap<TaskName, f64>) -> Result<Self> {
        if weights.is_empty() {
            return Ok(self);
        }
        for (&task, &w) in weights {
            let mut found = false;
            for g in self.groups.iter_mut().filter(|g| g.task == TaskId::Main(task)) {
                (g.weight, found) = (w, true);
            }
            if !found {
                let here: Vec<&str> = self.groups.iter().map(|g| g.task.name()).collect();
                bail!(
                    "task weight for {}, which has no training episodes (tasks here: {here:?})",
                    task.name()
                );
            }
        }
        self.weighted = true;
        Ok(self)
    }

    /// One of embodiment `e`'s groups, drawn alike or by the task weights.
    fn draw_group(&self, e: usize, rng: &mut impl Rng) -> &Group {
        let ids = &self.groups_of[e];
        let k = if self.weighted {
            let (u, total) =
                (rng.random::<f64>(), ids.iter().map(|&g| self.groups[g].weight).sum::<f64>());
            let mut cumulative = 0.0;
            ids.iter()
                .position(|&g| {
                    cumulative += self.groups[g].weight / total;
                    u < cumulative
                })
                .unwrap_or(ids.len() - 1)
        } else {
            rng.random_range(0..ids.len())
        };
        &self.groups[ids[k]]
    }

    /// Gives every camera of every frame its frozen-encoder tokens, from `cache` (computed there
    /// when missing); batches then carry `Camera::Tokens`.
    pub fn attach_tokens(&mut self, cache: &FeatureCache) -> Result<()> {
        let tokens =
            cache.fill(self.episodes.iter().map(|e| (e.id.as_str(), e.images.as_slice())))?;
        self.episodes.iter_mut().zip(tokens).for_each(|(e, t)| e.tokens = Some(t));
        Ok(())
    }

    /// The width D of the attached tokens, if any.
    pub fn token_dim(&self) -> Option<usize> {
        self.episodes.first()?.tokens.as_ref().and_then(|t| t.dims().last().copied())
    }

    /// Re-expresses every frame in `standardizer`'s units instead of the statistics fitted to
    /// these episodes: held-out episodes given to a trained model as its training data were.
    /// Main-robot datasets only.
    pub fn restandardize(&mut self, standardizer: Standardizer) -> Result<()> {
        if self.embodiments.len() != 1 || self.embodiments[0].id != EMBODIMENT {
            bail!("restandardizing is for {EMBODIMENT} episodes alone");
        }
        for ep in &mut self.episodes {
            let task = ep.task.name();
            let (old, new) = (
                self.standardizer.for_task(EMBODIMENT, task)?,
                standardizer.for_task(EMBODIMENT, task)?,
            );
            for row in &mut ep.proprio {
                *row = new.state.standardize(&old.state.destandardize(row)?)?;
            }
            for row in &mut ep.action {
                *row = new.action.standardize(&old.action.destandardize(row)?)?;
            }
        }
        self.standardizer = standardizer;
        Ok(())
    }

    pub fn standardizer(&self) -> &Standardizer {
        &self.standardizer
    }

    /// The statistics `ep` is scaled by.
    fn stats(&self, ep: &Episode) -> &EmbodimentStats {
        self.standardizer
            .for_task(&self.embodiments[ep.embodiment].id, ep.task.name())
            .expect("fitted at construction")
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn num_windows(&self) -> usize {
        self.windows.len()
    }

    pub fn image_size(&self) -> (usize, usize) {
        self.image_size
    }

    /// Tasks present, each with its episode count (`<embodiment>/<task>` when several
    /// embodiments are).
    pub fn task_counts(&self) -> Vec<(String, usize)> {
        let mut counts: BTreeMap<(usize, TaskId), usize> = BTreeMap::new();
        self.episodes.iter().for_each(|e| *counts.entry((e.embodiment, e.task)).or_default() += 1);
        let label = |e: usize, t: TaskId| {
            if self.embodiments.len() > 1 {
                format!("{}/{}", self.embodiments[e].id, t.name())
            } else {
                t.name().into()
            }
        };
        counts.into_iter().map(|((e, t), n)| (label(e, t), n)).collect()
    }

    /// Per camera, the windows' frames as [B, h, 3, H, W] pixels in [0, 1].
    fn pixel_cameras(&self, samples: &[Sample], h: usize, dev: &Device) -> Result<Vec<Camera>> {
        let (b, (w, hh)) = (samples.len(), self.image_size);
        let plane = w * hh;
        let cameras =
            samples.first().map_or(0, |&s| self.embodiments[self.embodiment_of(s)].cameras);
        let mut cams = vec![vec![0f32; b * h * 3 * plane]; cameras];
        for (i, &s) in samples.iter().enumerate() {
            let ep = &self.episodes[self.windows[s.window].0];
            for (k, &f) in self.window_of(s, h, 1).obs.iter().enumerate() {
                for (cam, img) in cams.iter_mut().zip(&ep.images[f]) {
                    to_chw(img, &mut cam[(i * h + k) * 3 * plane..][..3 * plane]);
                }
            }
        }
        cams.into_iter()
            .map(|c| Ok(Camera::Pixels(Tensor::from_vec(c, (b, h, 3, hh, w), dev)?)))
            .collect()
    }

    /// Per camera, the windows' frames as [B, h, N, D] frozen-encoder tokens.
    fn token_cameras(&self, samples: &[Sample], h: usize, dev: &Device) -> Result<Vec<Camera>> {
        let windows = samples
            .iter()
            .map(|&s| {
                let ep = &self.episodes[self.windows[s.window].0];
                let tokens =
                    ep.tokens.as_ref().context("every episode has tokens once attached")?;
                let frames: Vec<u32> =
                    self.window_of(s, h, 1).obs.iter().map(|&f| f as u32).collect();
                Ok(tokens.index_select(&Tensor::new(frames, tokens.device())?, 0)?)
            })
            .collect::<Result<Vec<_>>>()?;
        // [B, h, cameras, N, D]
        let all = Tensor::stack(&windows, 0)?.to_dtype(candle_core::DType::F32)?.to_device(dev)?;
        (0..all.dim(2)?)
            .map(|c| Ok(Camera::Tokens(all.narrow(2, c, 1)?.squeeze(2)?.contiguous()?)))
            .collect()
    }

    /// `b` windows drawn with replacement, task-balanced: a task uniformly (or by the task
    /// weights, `with_task_weights`), then one of its windows uniformly, each with a uniformly
    /// drawn paraphrase. Drawing windows uniformly instead would train each task in proportion
    /// to its episode length (stirring's episodes are 3.6 times pick_cup's), while the SR table
    /// weighs every task the same. With probability `first_frames` the window is one at an
    /// episode's first frame (`[train] first_frames`).
    ///
    /// With several embodiments (the pretraining corpus) all `b` come from one, drawn alike:
    /// embodiments differ in camera count, and a batch holds one set of cameras.
    pub fn sample(&self, rng: &mut impl Rng, b: usize, first_frames: f64) -> Vec<Sample> {
        let e = if self.embodiments.len() > 1 {
            rng.random_range(0..self.embodiments.len())
        } else {
            0
        };
        (0..b)
            .map(|_| {
                let group = self.draw_group(e, rng);
                // The coin is tossed only when on: off draws the same sequence as before the option.
                let from = if first_frames > 0.0 && rng.random_bool(first_frames) {
                    &group.starts
                } else {
                    &group.windows
                };
                Sample {
                    window: from[rng.random_range(0..from.len())],
                    prompt: rng.random_range(0..10),
                }
            })
            .collect()
    }

    /// The embodiment index of a sample's episode.
    fn embodiment_of(&self, s: Sample) -> usize {
        self.episodes[self.windows[s.window].0].embodiment
    }

    /// Every episode's first-frame window with its first paraphrase, beside the episode's id
    /// (`<task>_<variant>_<seed>`, as its MCAP file is named), in the dataset's episode order.
    pub fn first_frame_samples(&self) -> Vec<(&str, Sample)> {
        self.groups
            .iter()
            .flat_map(|g| &g.starts)
            .map(|&w| {
                (self.episodes[self.windows[w].0].id.as_str(), Sample { window: w, prompt: 0 })
            })
            .collect()
    }

    /// Per statistics key (`Standardizer::key`) and canonical slot, the spread (standard
    /// deviation) of the episodes' first standardized states around their task's mean: how
    /// much the seeded reset, and the scene, move each slot before anything happens. Pooled
    /// within the tasks that share one scale, so tasks that start differently do not count as
    /// spread.
    pub fn initial_state_spread(&self) -> BTreeMap<String, Vec<f32>> {
        let mut by_task: BTreeMap<(String, TaskId), Vec<&[f32]>> = BTreeMap::new();
        self.episodes.iter().for_each(|e| {
            by_task.entry((self.stats_key(e), e.task)).or_default().push(&e.proprio[0])
        });
        let mut pooled: BTreeMap<String, (Vec<f64>, usize)> = BTreeMap::new();
        for ((key, _), firsts) in &by_task {
            let (sum_sq, dof) =
                pooled.entry(key.clone()).or_insert_with(|| (vec![0f64; NUM_SLOTS], 0));
            let n = firsts.len() as f64;
            for (k, acc) in sum_sq.iter_mut().enumerate() {
                let mean = firsts.iter().map(|p| p[k] as f64).sum::<f64>() / n;
                *acc += firsts.iter().map(|p| (p[k] as f64 - mean).powi(2)).sum::<f64>();
            }
            *dof += firsts.len() - 1;
        }
        let deviation = |(sum_sq, dof): (Vec<f64>, usize)| {
            sum_sq
                .iter()
                .map(|s| if dof == 0 { 0.0 } else { (s / dof as f64).sqrt() as f32 })
                .collect()
        };
        pooled.into_iter().map(|(key, acc)| (key, deviation(acc))).collect()
    }

    /// The statistics key sample `s` is scaled under, as [`Self::initial_state_spread`] names it.
    pub fn stats_key_of(&self, s: Sample) -> String {
        self.stats_key(&self.episodes[self.windows[s.window].0])
    }

    fn stats_key(&self, ep: &Episode) -> String {
        self.standardizer.key(&self.embodiments[ep.embodiment].id, ep.task.name())
    }

    /// The prompt of a sample: paraphrase `prompt` of its task.
    pub fn prompt(&self, s: Sample) -> &'static str {
        self.episodes[self.windows[s.window].0].prompts[s.prompt]
    }

    /// The window of a sample, in frame indices.
    pub fn window_of(&self, s: Sample, h: usize, n: usize) -> Window {
        let (e, t) = self.windows[s.window];
        window(self.episodes[e].images.len(), t, h, n)
    }

    /// A training batch of h-step observations and n-step standardized action chunks; the
    /// samples must share one embodiment (as [`Dataset::sample`] draws them).
    pub fn batch(
        &self,
        samples: &[Sample],
        h: usize,
        n: usize,
        prompts: &PromptEncoder,
        dev: &Device,
    ) -> Result<Batch> {
        let b = samples.len();
        let e = samples.first().map_or(0, |&s| self.embodiment_of(s));
        if samples.iter().any(|&s| self.embodiment_of(s) != e) {
            bail!("a batch mixes embodiments; their cameras and slots differ");
        }
        let mut proprio = Vec::with_capacity(b * h * NUM_SLOTS);
        let (mut action, mut pad) =
            (Vec::with_capacity(b * n * NUM_SLOTS), Vec::with_capacity(b * n));
        let (mut history, mut history_pad) =
            (Vec::with_capacity(b * (h - 1) * NUM_SLOTS), Vec::with_capacity(b * (h - 1)));
        for &s in samples {
            let ep = &self.episodes[self.windows[s.window].0];
            let win = self.window_of(s, h, n);
            win.obs.iter().for_each(|&f| proprio.extend_from_slice(&ep.proprio[f]));
            win.actions.iter().for_each(|&f| action.extend_from_slice(&ep.action[f]));
            pad.extend_from_slice(&win.pad);
            win.history.iter().for_each(|&f| history.extend_from_slice(&ep.action[f]));
            history_pad.extend_from_slice(&win.history_pad);
        }
        // A one-step window has no earlier frames.
        let action_history = if h > 1 {
            Some(ActionHistory {
                action: Tensor::from_vec(history, (b, h - 1, NUM_SLOTS), dev)?,
                pad: Tensor::from_vec(history_pad, (b, h - 1), dev)?,
            })
        } else {
            None
        };
        let cameras = if self.episodes.first().is_some_and(|e| e.tokens.is_some()) {
            self.token_cameras(samples, h, dev)?
        } else {
            self.pixel_cameras(samples, h, dev)?
        };
        // One embodiment, so one mask, whichever task's statistics it is read from.
        let stats = self.stats(
            &self.episodes[self.windows[samples.first().context("an empty batch")?.window].0],
        );
        let texts: Vec<&str> = samples.iter().map(|&s| self.prompt(s)).collect();
        Ok(Batch {
            obs: ObsWindow {
                cameras,
                proprio: Tensor::from_vec(proprio, (b, h, NUM_SLOTS), dev)?,
                proprio_mask: stats.state.mask_tensor(dev)?,
                embodiment: Some(self.embodiments[e].number),
            },
            prompt: prompts.encode(&texts, dev)?,
            action: Tensor::from_vec(action, (b, n, NUM_SLOTS), dev)?,
            action_pad: Tensor::from_vec(pad, (b, n), dev)?,
            action_mask: Some(stats.action.mask_tensor(dev)?),
            action_history,
        })
    }
}

/// Hides each window's proprioception with probability `p`: its row of the now [B, P]
/// proprio mask is zeroed, as for an embodiment that reports no state. The idea it tests: a
/// window's own state and velocity predict most of its chunk (an arm in motion keeps moving),
/// so a model trained on full state may learn little from the cameras, which alone say where
/// the object is and which arm should go; on the hidden windows nothing else can.
pub fn hide_proprio(batch: &mut Batch, p: f64, rng: &mut impl Rng) -> Result<()> {
    let b = batch.action.dim(0)?;
    let keep: Vec<f32> = (0..b).map(|_| if rng.random_bool(p) { 0.0 } else { 1.0 }).collect();
    let keep = Tensor::from_vec(keep, (b, 1), batch.action.device())?;
    batch.obs.proprio_mask = keep.broadcast_mul(&batch.obs.proprio_mask.unsqueeze(0)?)?;
    Ok(())
}

/// Initial-state noise augmentation: each window's proprioception [B, h, slots] moves by its
/// own Gaussian offset, `scale[w * slots + k]` standard deviations in window w's slot k, the
/// same at all h frames (so the window's velocity, the difference between its frames, is
/// kept). With each window's scale a multiple of its statistics' row of
/// [`Dataset::initial_state_spread`], a state says where the arm is, to within that spread, but
/// no longer which episode it came from.
pub fn jitter_proprio(batch: &mut Batch, scale: &[f32], rng: &mut impl Rng) -> Result<()> {
    let (b, _, p) = batch.obs.proprio.dims3()?;
    if scale.len() != b * p {
        bail!("proprio noise: {} slot scales for {b} windows of {p} proprio slots", scale.len());
    }
    let offsets: Vec<f32> = scale.iter().map(|s| s * policies::rng::normal_f32(rng)).collect();
    let offsets = Tensor::from_vec(offsets, (b, 1, p), batch.obs.proprio.device())?;
    batch.obs.proprio = batch.obs.proprio.broadcast_add(&offsets)?;
    Ok(())
}

/// Random-shift augmentation (DrQ; Diffusion Policy's random crop): every camera of every
/// window moves by its own (dx, dy), each drawn from [-max, max], the same for all h frames of
/// the window; pixels shifted in from outside repeat the edge. On 50 scenes per task the model
/// learned the scenes rather than where the object is (`results/ablations/pick_cup_long/`).
pub fn shift_images(batch: &mut Batch, max: usize, rng: &mut impl Rng) -> Result<()> {
    let m = max as i64;
    for cam in &mut batch.obs.cameras {
        let Camera::Pixels(px) = cam else {
            bail!("train.image_shift needs pixel cameras; this model takes frozen-encoder tokens");
        };
        let (b, t, c, h, w) = px.dims5()?;
        let src = px.flatten_all()?.to_vec1::<f32>()?;
        let mut dst = vec![0f32; src.len()];
        let window = t * c * h * w;
        for (s, d) in src.chunks_exact(window).zip(dst.chunks_exact_mut(window)) {
            let (dx, dy) = (rng.random_range(-m..=m), rng.random_range(-m..=m));
            let from =
                |i: usize, n: usize, by: i64| (i as i64 + by).clamp(0, n as i64 - 1) as usize;
            for (sp, dp) in s.chunks_exact(h * w).zip(d.chunks_exact_mut(h * w)) {
                for y in 0..h {
                    let row = &sp[from(y, h, dy) * w..][..w];
                    for (x, v) in dp[y * w..][..w].iter_mut().enumerate() {
                        *v = row[from(x, w, dx)];
                    }
                }
            }
        }
        *px = Tensor::from_vec(dst, (b, t, c, h, w), px.device())?;
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::SeedableRng;
    use tasks::layout::{self, ActionMode};
    use tasks::{EpisodeMeta, Frame};

    /// A synthetic episode in the real layouts: frame k has proprio/action values that encode
    /// k, and each camera image is filled with the value k (and the camera index in green).
    pub fn synthetic(task: TaskName, seed: u64, len: usize, size: usize) -> EpisodeRecord {
        let meta = EpisodeMeta {
            task: task.name().into(),
            variant: Variant::InDistribution.name().into(),
            seed,
            embodiment: EMBODIMENT.into(),
            prompt: task.create().prompts()[0].into(),
            control_hz: 10.0,
            action_mode: ActionMode::EndEffector.name().into(),
            cameras: tasks::CAMERAS.iter().map(|c| c.to_string()).collect(),
            proprio_names: layout::proprio_spec().element_names,
            action_names: layout::action_spec(ActionMode::EndEffector).element_names,
            success: true,
        };
        let frames = (0..len)
            .map(|k| Frame {
                time: k as f64 * 0.1,
                images: (0..tasks::CAMERAS.len())
                    .map(|c| Image {
                        width: size,
                        height: size,
                        rgb: [k as u8, c as u8, 255].repeat(size * size),
                    })
                    .collect(),
                proprio: (0..layout::PROPRIO_DIM)
                    .map(|d| k as f32 * 0.01 + d as f32 + seed as f32)
                    .collect(),
                action: (0..20)
                    .map(|d| (k as f32 * 0.1 + d as f32).sin() + seed as f32 * 0.1)
                    .collect(),
            })
            .collect();
        EpisodeRecord { meta, frames }
    }

    #[test]
    fn windows_clamp_at_the_start_and_pad_at_the_end() {
        let w = window(10, 0, 2, 4);
        assert_eq!(w.obs, vec![0, 0]);
        assert_eq!(w.actions, vec![0, 1, 2, 3]);
        assert_eq!(w.pad, vec![1.0; 4]);
        assert_eq!((w.history, w.history_pad), (vec![0], vec![0.0]));
        let w = window(10, 5, 3, 4);
        assert_eq!(w.obs, vec![3, 4, 5]);
        assert_eq!((w.history, w.history_pad), (vec![3, 4], vec![1.0, 1.0]));
        // Frame -1 is before the start, frame 0 is the episode's first.
        let w = window(10, 1, 3, 4);
        assert_eq!((w.obs, w.history, w.history_pad), (vec![0, 0, 1], vec![0, 0], vec![0.0, 1.0]));
        assert!(window(10, 4, 1, 4).history.is_empty());
        let w = window(10, 8, 2, 4);
        assert_eq!(w.obs, vec![7, 8]);
        assert_eq!(w.actions, vec![8, 9, 9, 9]);
        assert_eq!(w.pad, vec![1.0, 1.0, 0.0, 0.0]);
        let w = window(3, 2, 2, 4);
        assert_eq!((w.actions, w.pad), (vec![2, 2, 2, 2], vec![1.0, 0.0, 0.0, 0.0]));
    }

    #[test]
    fn sampling_balances_tasks_whatever_their_episode_lengths() -> Result<()> {
        // pick_cup has 4 windows, pour 40: uniform windows would give pick_cup 1 in 11.
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 4, 8), synthetic(TaskName::Pour, 1, 40, 8)],
            StatsScope::Embodiment,
        )?;
        let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(7), 4000, 0.0);
        let pick_cup = samples.iter().filter(|s| s.window < 4).count();
        assert!((1800..2200).contains(&pick_cup), "{pick_cup} of 4000 draws from pick_cup");
        // Every window of both tasks is drawn.
        let distinct: std::collections::BTreeSet<usize> =
            samples.iter().map(|s| s.window).collect();
        assert_eq!(distinct.len(), 44);
        Ok(())
    }

    /// A reach episode of `robot` in its recorded layout, values varying with the frame.
    fn synthetic_reach(
        robot: tasks::embodiment::Robot,
        seed: u64,
        len: usize,
        size: usize,
    ) -> EpisodeRecord {
        let spec = robot.spec();
        let (p, a) = (spec.proprio_names().len(), spec.action_names().len());
        let meta = EpisodeMeta {
            task: PretrainingTask::Reach.name().into(),
            variant: Variant::InDistribution.name().into(),
            seed,
            embodiment: robot.id().into(),
            prompt: PretrainingTask::Reach.prompts()[0].into(),
            control_hz: 20.0,
            action_mode: spec.action_mode.name().into(),
            cameras: spec.cameras.clone(),
            proprio_names: spec.proprio_names(),
            action_names: spec.action_names(),
            success: true,
        };
        let frames = (0..len)
            .map(|k| Frame {
                time: k as f64 * 0.05,
                images: (0..spec.cameras.len())
                    .map(|c| Image {
                        width: size,
                        height: size,
                        rgb: [k as u8, c as u8, 9].repeat(size * size),
                    })
                    .collect(),
                proprio: (0..p).map(|d| (k + d) as f32 * 0.1 + seed as f32).collect(),
                action: (0..a).map(|d| (k as f32 * 0.2 + d as f32).cos() + seed as f32).collect(),
            })
            .collect();
        EpisodeRecord { meta, frames }
    }

    /// The corpus: every batch holds one embodiment, with that embodiment's cameras and its
    /// own slots masked in; every embodiment is drawn.
    #[test]
    fn corpus_batches_hold_one_embodiment_each() -> Result<()> {
        use tasks::embodiment::Robot;
        let robots = [Robot::FrankaPanda, Robot::Ur5eRobotiq, Robot::KinovaJaco, Robot::Fr5Single];
        let records = robots
            .iter()
            .flat_map(|&r| (0..2).map(move |seed| synthetic_reach(r, seed, 5, 8)))
            .collect();
        let ds = Dataset::from_records(records, StatsScope::Embodiment)?;
        let labels: Vec<String> =
            ds.task_counts().into_iter().map(|(t, n)| format!("{t} {n}")).collect();
        assert_eq!(labels.len(), 4, "{labels:?}");
        assert!(labels.contains(&"kinova_jaco/reach 2".to_string()), "{labels:?}");
        let prompts = PromptEncoder::words_of_tasks();
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..40 {
            let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(seed), 6, 0.3);
            let e = ds.embodiment_of(samples[0]);
            assert!(samples.iter().all(|&s| ds.embodiment_of(s) == e));
            seen.insert(e);
            let batch = ds.batch(&samples, 2, 4, &prompts, &Device::Cpu)?;
            let spec = Robot::parse(&ds.embodiments[e].id).unwrap().spec();
            assert_eq!(batch.obs.cameras.len(), spec.cameras.len(), "{}", spec.robot.id());
            let want = ds.standardizer().get(spec.robot.id())?.state.mask();
            assert_eq!(batch.obs.proprio_mask.to_vec1::<f32>()?, want);
            assert!(
                samples.iter().all(|&s| PretrainingTask::Reach.prompts().contains(&ds.prompt(s)))
            );
        }
        // Every word of reach's prompts is in the shared vocabulary (id 1 = unknown).
        let policies::policy::Prompt::Tokens { ids, .. } =
            prompts.encode(&PretrainingTask::Reach.prompts(), &Device::Cpu)?
        else {
            panic!("words encode to token ids")
        };
        assert!(!ids.flatten_all()?.to_vec1::<u32>()?.contains(&1));
        assert_eq!(seen.len(), 4, "every embodiment is drawn");
        // Mixing embodiments in one batch is refused; so is an embodiment nobody knows.
        let mixed =
            [Sample { window: 0, prompt: 0 }, Sample { window: ds.num_windows() - 1, prompt: 0 }];
        assert!(ds.batch(&mixed, 2, 4, &prompts, &Device::Cpu).is_err());
        let mut stranger = synthetic_reach(Robot::FrankaPanda, 0, 3, 8);
        stranger.meta.embodiment = "baxter".into();
        let err = format!(
            "{:#}",
            Dataset::from_records(vec![stranger], StatsScope::Embodiment).err().unwrap()
        );
        assert!(err.contains("baxter"), "{err}");
        Ok(())
    }

    #[test]
    fn task_weights_set_each_tasks_share_of_the_draws() -> Result<()> {
        let records =
            || vec![synthetic(TaskName::PickCup, 0, 4, 8), synthetic(TaskName::Pour, 1, 40, 8)];
        let ds = Dataset::from_records(records(), StatsScope::Embodiment)?
            .with_task_weights(&BTreeMap::from([(TaskName::PickCup, 3.0)]))?;
        let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(7), 4000, 0.0);
        let pick_cup = samples.iter().filter(|s| s.window < 4).count();
        assert!(
            (2850..3150).contains(&pick_cup),
            "{pick_cup} of 4000 draws from pick_cup, weight 3 of 4"
        );
        // No weights: the draws are those of an unweighted dataset, sample for sample.
        let plain = Dataset::from_records(records(), StatsScope::Embodiment)?;
        let unweighted = plain.with_task_weights(&BTreeMap::new())?;
        let draw = |d: &Dataset| d.sample(&mut rand::rngs::SmallRng::seed_from_u64(9), 50, 0.3);
        assert_eq!(
            draw(&unweighted),
            draw(&Dataset::from_records(records(), StatsScope::Embodiment)?)
        );
        // A weight for a task without episodes is refused.
        let err = Dataset::from_records(records(), StatsScope::Embodiment)?
            .with_task_weights(&BTreeMap::from([(TaskName::Stirring, 2.0)]))
            .err()
            .unwrap();
        assert!(err.to_string().contains("stirring"), "{err}");
        Ok(())
    }

    #[test]
    fn shifted_images_move_whole_windows_by_at_most_the_given_pixels() -> Result<()> {
        let (b, t, h, w) = (64, 2, 8, 8);
        // Pixel (y, x) of frame k holds 100 k + 10 y + x, so a shift is readable from the values.
        let v: Vec<f32> = (0..b * t * 3 * h * w)
            .map(|i| ((i / (3 * h * w)) % t * 100 + (i % (h * w)) / w * 10 + i % w) as f32)
            .collect();
        let px = Tensor::from_vec(v, (b, t, 3, h, w), &Device::Cpu)?;
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 8)],
            StatsScope::Embodiment,
        )?;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(4);
        let mut batch = ds.batch(
            &ds.sample(&mut rng, b, 0.0),
            t,
            4,
            &PromptEncoder::words_of_tasks(),
            &Device::Cpu,
        )?;
        batch.obs.cameras = vec![Camera::Pixels(px)];
        shift_images(&mut batch, 2, &mut rng)?;
        let Camera::Pixels(out) = &batch.obs.cameras[0] else { unreachable!() };
        let out = out.flatten_all()?.to_vec1::<f32>()?;
        let mut shifts = std::collections::BTreeSet::new();
        for (i, window) in out.chunks_exact(t * 3 * h * w).enumerate() {
            // Pixel (4, 4) is far enough from the edges to show the shift unclamped.
            let centre = window[4 * w + 4] as i64;
            let (dy, dx) = (centre / 10 - 4, centre % 10 - 4);
            assert!(dx.abs() <= 2 && dy.abs() <= 2, "window {i} moved by ({dx}, {dy})");
            shifts.insert((dx, dy));
            for (j, &got) in window.iter().enumerate() {
                let (k, y, x) = (j / (3 * h * w), (j % (h * w)) / w, j % w);
                let (sy, sx) = ((y as i64 + dy).clamp(0, 7), (x as i64 + dx).clamp(0, 7));
                assert_eq!(
                    got,
                    (k as i64 * 100 + sy * 10 + sx) as f32,
                    "window {i}, frame {k}, pixel ({y}, {x})"
                );
            }
        }
        assert!(shifts.len() > 10, "only {} distinct shifts over {b} windows", shifts.len());
        Ok(())
    }

    #[test]
    fn hidden_proprio_zeroes_whole_rows_of_the_mask_at_the_given_rate() -> Result<()> {
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 16)],
            StatsScope::Embodiment,
        )?;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
        let samples = ds.sample(&mut rng, 400, 0.0);
        let mut batch = ds.batch(&samples, 2, 4, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
        let full = batch.obs.proprio_mask.to_vec1::<f32>()?;
        hide_proprio(&mut batch, 0.3, &mut rng)?;
        let rows = batch.obs.proprio_mask.to_vec2::<f32>()?;
        assert_eq!(rows.len(), 400);
        assert!(
            rows.iter().all(|r| r == &full || r.iter().all(|&v| v == 0.0)),
            "rows are kept or hidden whole"
        );
        let hidden = rows.iter().filter(|r| r.iter().all(|&v| v == 0.0)).count();
        assert!((90..150).contains(&hidden), "{hidden} of 400 hidden at p = 0.3");
        Ok(())
    }

    #[test]
    fn initial_state_spread_is_the_within_task_deviation_of_first_states() -> Result<()> {
        // Synthetic first states are d + seed in raw slot d, +0.01 per frame. With seeds 0, 1, 2
        // of pick_cup and seed 10 of pour (6 frames each) a slot's raw range is d..d + 10.05, so
        // min-max scaling multiplies by 2 / 10.05; pick_cup's three first states have a standard
        // deviation of 1 (raw), pour's single one adds an offset but no spread.
        let records = (0..3)
            .map(|s| synthetic(TaskName::PickCup, s, 6, 8))
            .chain([synthetic(TaskName::Pour, 10, 6, 8)])
            .collect();
        let ds = Dataset::from_records(records, StatsScope::Embodiment)?;
        let used = &ds.stats(&ds.episodes[0]).state.slots;
        let spreads = ds.initial_state_spread();
        assert_eq!(spreads.keys().collect::<Vec<_>>(), [EMBODIMENT]);
        let spread = &spreads[EMBODIMENT];
        assert_eq!(spread.len(), NUM_SLOTS);
        for (k, got) in spread.iter().enumerate() {
            let want = if used.contains(&k) { 2.0 / 10.05 } else { 0.0 };
            assert!((got - want).abs() < 1e-4, "slot {k}: {got} vs {want}");
        }
        Ok(())
    }

    #[test]
    fn restandardized_episodes_read_as_under_the_given_statistics() -> Result<()> {
        // Episode 0 alone has its own min-max; given the statistics of episodes 0 and 1 its
        // batches must equal those the two-episode dataset makes of it.
        let both = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 8), synthetic(TaskName::PickCup, 1, 6, 8)],
            StatsScope::Embodiment,
        )?;
        let mut alone = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 8)],
            StatsScope::Embodiment,
        )?;
        let prompts = PromptEncoder::words_of_tasks();
        let window = [Sample { window: 3, prompt: 0 }];
        let before = alone.batch(&window, 2, 4, &prompts, &Device::Cpu)?;
        alone.restandardize(both.standardizer().clone())?;
        let (got, want) = (
            alone.batch(&window, 2, 4, &prompts, &Device::Cpu)?,
            both.batch(&window, 2, 4, &prompts, &Device::Cpu)?,
        );
        let diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
            Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
        };
        assert!(
            diff(&got.obs.proprio, &want.obs.proprio)? < 1e-5
                && diff(&got.action, &want.action)? < 1e-5
        );
        assert!(
            diff(&before.obs.proprio, &want.obs.proprio)? > 0.1,
            "the two statistics differ to begin with"
        );
        Ok(())
    }

    #[test]
    fn per_task_statistics_scale_each_task_over_its_own_range() -> Result<()> {
        let records =
            vec![synthetic(TaskName::PickCup, 0, 6, 8), synthetic(TaskName::Pour, 1, 40, 8)];
        let ds = Dataset::from_records(records, StatsScope::Task)?;
        let keys = |m: &BTreeMap<String, Vec<f32>>| m.keys().cloned().collect::<Vec<_>>();
        assert_eq!(
            keys(&ds.initial_state_spread()),
            [format!("{EMBODIMENT}/pick_cup"), format!("{EMBODIMENT}/pour")]
        );
        for ep in &ds.episodes {
            // Each task is one episode here, so each of its action slots spans exactly [-1, 1].
            for &k in &ds.stats(ep).action.slots {
                let column = ep.action.iter().map(|row| row[k]);
                let (lo, hi) = column
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
                assert!(
                    (lo + 1.0).abs() < 1e-5 && (hi - 1.0).abs() < 1e-5,
                    "{} slot {k}: [{lo}, {hi}]",
                    ep.id
                );
            }
        }
        // Under one scale for both tasks, the short pick_cup episode does not reach both ends.
        let shared = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 8), synthetic(TaskName::Pour, 1, 40, 8)],
            StatsScope::Embodiment,
        )?;
        let pick = &shared.episodes[0];
        assert!(
            shared
                .stats(pick)
                .action
                .slots
                .iter()
                .any(|&k| pick.action.iter().all(|row| row[k] < 0.9))
        );
        Ok(())
    }

    #[test]
    fn jittered_proprio_moves_each_window_by_one_offset_of_the_given_scale() -> Result<()> {
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 8)],
            StatsScope::Embodiment,
        )?;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let samples = ds.sample(&mut rng, 400, 0.0);
        let mut batch = ds.batch(&samples, 2, 4, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
        let before = batch.obs.proprio.clone();
        let mut scale = vec![0f32; 400 * NUM_SLOTS];
        (0..400).for_each(|w| scale[w * NUM_SLOTS + 3] = 0.5);
        jitter_proprio(&mut batch, &scale, &mut rng)?;
        let moved = (&batch.obs.proprio - &before)?.to_vec3::<f32>()?;
        let offsets: Vec<f32> = moved.iter().map(|w| w[0][3]).collect();
        for w in &moved {
            assert!(
                w[0].iter().zip(&w[1]).all(|(a, b)| (a - b).abs() < 1e-5),
                "both frames of a window move alike"
            );
            assert!(w[0].iter().enumerate().all(|(k, &v)| k == 3 || v == 0.0), "only slot 3 moves");
        }
        let std = (offsets.iter().map(|v| v * v).sum::<f32>() / offsets.len() as f32).sqrt();
        assert!((0.45..0.55).contains(&std), "offset deviation {std} for scale 0.5");
        assert!(jitter_proprio(&mut batch, &scale[..NUM_SLOTS], &mut rng).is_err());
        Ok(())
    }

    #[test]
    fn batches_carry_the_window_frames_and_masks() -> Result<()> {
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 16), synthetic(TaskName::Pour, 1, 5, 16)],
            StatsScope::Embodiment,
        )?;
        assert_eq!((ds.num_episodes(), ds.num_windows()), (2, 11));
        // Window 5 is frame 5 of episode 0 (its last), window 6 frame 0 of episode 1.
        let samples = [Sample { window: 5, prompt: 3 }, Sample { window: 6, prompt: 0 }];
        let prompts = PromptEncoder::words_of_tasks();
        let batch = ds.batch(&samples, 2, 4, &prompts, &Device::Cpu)?;
        assert_eq!(
            batch.action_pad.to_vec2::<f32>()?,
            vec![vec![1.0, 0.0, 0.0, 0.0], vec![1.0; 4]]
        );
        let Camera::Pixels(px) = &batch.obs.cameras[1] else { panic!("pixels") };
        assert_eq!(px.dims(), &[2, 2, 3, 16, 16]);
        // Red holds the frame index, green the camera, blue is 255: [0, 1] after scaling.
        let red = px.narrow(2, 0, 1)?.mean((2, 3, 4))?.flatten_all()?.to_vec1::<f32>()?;
        for (got, frame) in red.iter().zip([4.0, 5.0, 0.0, 0.0]) {
            assert!((got - frame / 255.0).abs() < 1e-6, "frames 4, 5 and clamped 0, 0: {red:?}");
        }
        assert_eq!(px.narrow(2, 1, 1)?.flatten_all()?.max(0)?.to_scalar::<f32>()?, 1.0 / 255.0);
        assert_eq!(px.narrow(2, 2, 1)?.flatten_all()?.min(0)?.to_scalar::<f32>()?, 1.0);
        // The padded action steps repeat the last real one.
        let a = batch.action.to_vec3::<f32>()?;
        assert_eq!(a[0][1], a[0][0]);
        assert_eq!(ds.prompt(samples[0]), TaskName::PickCup.create().prompts()[3]);
        let mask = batch.action_mask.unwrap().to_vec1::<f32>()?;
        assert_eq!(mask.iter().sum::<f32>(), 20.0);
        assert_eq!(batch.obs.proprio_mask.to_vec1::<f32>()?.iter().sum::<f32>(), 44.0);
        Ok(())
    }

    #[test]
    fn batches_carry_the_actions_before_the_chunk() -> Result<()> {
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 8)],
            StatsScope::Embodiment,
        )?;
        let prompts = PromptEncoder::words_of_tasks();
        // Windows at frames 4, 0 and 1 of the episode, h = 3.
        let samples = [4, 0, 1].map(|window| Sample { window, prompt: 0 });
        let batch = ds.batch(&samples, 3, 2, &prompts, &Device::Cpu)?;
        let history = batch.action_history.as_ref().expect("h = 3 has a history");
        assert_eq!(history.action.dims(), &[3, 2, NUM_SLOTS]);
        assert_eq!(
            history.pad.to_vec2::<f32>()?,
            vec![vec![1.0, 1.0], vec![0.0, 0.0], vec![0.0, 1.0]]
        );
        let rows = history.action.to_vec3::<f32>()?;
        let action = &ds.episodes[0].action;
        assert_eq!(
            rows[0],
            vec![action[2].clone(), action[3].clone()],
            "frames 2 and 3 before t = 4"
        );
        assert_eq!(
            rows[1],
            vec![action[0].clone(), action[0].clone()],
            "before the start frame 0 repeats"
        );
        assert_eq!(
            rows[2],
            vec![action[0].clone(), action[0].clone()],
            "frame -1 clamped, then frame 0"
        );
        // The history continues into the chunk: the action at t follows.
        assert_eq!(batch.action.to_vec3::<f32>()?[0][0], action[4]);
        assert!(ds.batch(&samples, 1, 2, &prompts, &Device::Cpu)?.action_history.is_none());
        Ok(())
    }

    #[test]
    fn attached_tokens_replace_the_pixels_frame_for_frame() -> Result<()> {
        let mut ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 6, 16), synthetic(TaskName::Pour, 1, 5, 16)],
            StatsScope::Embodiment,
        )?;
        let root =
            std::env::temp_dir().join(format!("tenma-dataset-tokens-{}", std::process::id()));
        let encoder = crate::train::features::tests::PoolEncoder::new(1.0);
        ds.attach_tokens(&FeatureCache::new(&root, &encoder))?;
        let samples = [Sample { window: 5, prompt: 3 }, Sample { window: 6, prompt: 0 }];
        let batch = ds.batch(&samples, 2, 4, &PromptEncoder::words_of_tasks(), &Device::Cpu)?;
        let Camera::Tokens(t) = &batch.obs.cameras[1] else { panic!("tokens once attached") };
        assert_eq!(t.dims(), &[2, 2, 4, 3]);
        // The pooled red channel is the frame index: frames 4, 5 of episode 0, then 0, 0 of episode 1.
        let red = t.narrow(3, 0, 1)?.mean((2, 3))?.flatten_all()?.to_vec1::<f32>()?;
        for (got, frame) in red.iter().zip([4.0, 5.0, 0.0, 0.0]) {
            assert!((got - frame / 255.0).abs() < 1e-4, "{red:?}");
        }
        std::fs::remove_dir_all(&root)?;
        Ok(())
    }

    #[test]
    fn standardizer_round_trips_the_dataset() -> Result<()> {
        let records =
            vec![synthetic(TaskName::PickCup, 0, 7, 16), synthetic(TaskName::Stirring, 3, 9, 16)];
        let ds = Dataset::from_records(records.clone(), StatsScope::Embodiment)?;
        let stats = ds.standardizer().get(EMBODIMENT)?;
        let json = Standardizer::from_json(&ds.standardizer().to_json()?)?;
        assert_eq!(&json, ds.standardizer());
        for (r, ep) in records.iter().zip(&ds.episodes) {
            for (f, (p, a)) in r.frames.iter().zip(ep.proprio.iter().zip(&ep.action)) {
                assert!(
                    p.iter().chain(a).all(|v| (-1.0 - 1e-5..=1.0 + 1e-5).contains(v)),
                    "outside [-1, 1]"
                );
                for (raw, back) in [
                    (&f.proprio, stats.state.destandardize(p)?),
                    (&f.action, stats.action.destandardize(a)?),
                ] {
                    for (x, y) in raw.iter().zip(back) {
                        assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "{x} vs {y}");
                    }
                }
            }
        }
        Ok(())
    }

    #[test]
    fn first_frames_draws_that_share_of_windows_at_episode_starts() -> Result<()> {
        // Two pick_cup episodes of 20 frames and one pour episode of 40: uniform windows start an
        // episode 1 time in 20 (pick_cup) or 40 (pour).
        let ds = Dataset::from_records(
            vec![
                synthetic(TaskName::PickCup, 0, 20, 8),
                synthetic(TaskName::PickCup, 1, 20, 8),
                synthetic(TaskName::Pour, 2, 40, 8),
            ],
            StatsScope::Embodiment,
        )?;
        let starts = [0, 20, 40];
        let n = 8000;
        let at_start = |f| {
            ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(3), n, f)
                .iter()
                .filter(|s| starts.contains(&s.window))
                .count()
        };
        let uniform = at_start(0.0) as f64 / n as f64;
        assert!((0.02..0.05).contains(&uniform), "{uniform}");
        // 0.3 of the draws at a start, plus 0.7 of the uniform share.
        let emphasised = at_start(0.3) as f64 / n as f64;
        assert!((0.30..0.35).contains(&emphasised), "{emphasised}");
        // Both pick_cup starts are drawn, and tasks stay balanced.
        let samples = ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(4), n, 0.5);
        assert!(samples.iter().any(|s| s.window == 0) && samples.iter().any(|s| s.window == 20));
        let pick_cup = samples.iter().filter(|s| s.window < 40).count();
        assert!((3700..4300).contains(&pick_cup), "{pick_cup} of {n} draws from pick_cup");
        // One first frame per episode, with its episode's id, for `tenma readout`.
        let firsts = ds.first_frame_samples();
        assert_eq!(firsts.iter().map(|(_, s)| s.window).collect::<Vec<_>>(), starts);
        assert!(
            firsts.iter().all(|(_, s)| ds.window_of(*s, 2, 4).obs == [0, 0]),
            "every window at its episode's first frame"
        );
        let ids: Vec<&str> = firsts.iter().map(|(id, _)| *id).collect();
        assert!(
            ids[0].starts_with("pick_cup")
                && ids[0].ends_with('0')
                && ids[2].starts_with("pour")
                && ids[2].ends_with('2'),
            "{ids:?}"
        );
        Ok(())
    }

    #[test]
    fn sampling_is_seeded() {
        let ds = Dataset::from_records(
            vec![synthetic(TaskName::PickCup, 0, 30, 16)],
            StatsScope::Embodiment,
        )
        .unwrap();
        let draw = |seed| ds.sample(&mut rand::rngs::SmallRng::seed_from_u64(seed), 8, 0.0);
        assert_eq!(draw(1), draw(1));
        assert_ne!(draw(1), draw(2));
    }

    #[test]
    fn loading_keeps_the_configured_tasks_seeds_and_variant() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("tenma-windows-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        let mut shifted = synthetic(TaskName::PickCup, 1, 4, 16);
        shifted.meta.variant = Variant::ObjectShift.name().into();
        let episodes = [
            synthetic(TaskName::PickCup, 0, 4, 16),
            synthetic(TaskName::PickCup, 1, 5, 16),
            synthetic(TaskName::PickCup, 2, 6, 16),
        ];
        for (k, e) in episodes.iter().chain([&shifted]).enumerate() {
            crate::dataset::write_episode(&dir.join(format!("{k}.mcap")), e)?;
        }
        let ds = Dataset::load(
            &dir,
            &BTreeMap::from([(TaskName::PickCup, 0..2)]),
            StatsScope::Embodiment,
        )?;
        assert_eq!((ds.num_episodes(), ds.num_windows()), (2, 9));
        let three = Dataset::load(
            &dir,
            &BTreeMap::from([(TaskName::PickCup, 1..3)]),
            StatsScope::Embodiment,
        )?;
        assert_eq!((three.num_episodes(), three.num_windows()), (2, 11));
        let err = Dataset::load(
            &dir,
            &BTreeMap::from([(TaskName::PickCup, 0..2), (TaskName::Pour, 0..2)]),
            StatsScope::Embodiment,
        )
        .err()
        .unwrap();
        assert!(format!("{err:#}").contains("no in_distribution episodes of task pour"), "{err:#}");
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }

    #[test]
    fn episodes_in_another_layout_are_refused() {
        let mut r = synthetic(TaskName::PickCup, 0, 4, 16);
        r.meta.action_mode = "joint".into();
        let err = Dataset::from_records(vec![r], StatsScope::Embodiment).err().unwrap();
        assert!(format!("{err:#}").contains("pick_cup seed 0: action_mode 'joint'"), "{err:#}");
    }
}
