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
use policies::standardizer::{ActionFrame, EmbodimentStats, NUM_SLOTS, Standardizer, StatsScope};
use rand::Rng;
use rayon::prelude::*;
use tasks::pretraining::PretrainingTask;
use tasks::task::{TaskName, Variant};
use tasks::{EpisodeRecord, Image};

use super::embodiment::{self, EMBODIMENT};
use super::language::PromptEncoder;
use crate::episodes::read_episode;
use crate::features::FeatureCache;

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
    /// Standardized [NUM_SLOTS] state vectors per frame.
    proprio: Vec<Vec<f32>>,
    /// The recorded state and action per frame, in the embodiment's own layouts: actions are
    /// standardized per window, where a relative action frame depends on the window's last
    /// observation ([`Dataset::with_action_frame`]).
    state: Vec<Vec<f32>>,
    action: Vec<Vec<f32>>,
    /// Frozen-encoder tokens [frames, cameras, N, D] (f16), once attached (empty before): of
    /// the recorded images at 0, of augmented copy k at k. Batches carry these instead of
    /// pixels.
    tokens: Vec<Tensor>,
}

/// Which window, which of its task's paraphrases is its prompt, and which copy of its images
/// it shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub window: usize,
    pub prompt: usize,
    /// 0: the images as recorded; k > 0: augmented copy k (`[train.image_augment]`), whose
    /// tokens are attached beside the recorded ones. Pixel batches carry the recorded images
    /// whatever the copy; `image_augment::augment_pixel_windows` augments them.
    pub copy: usize,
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
                    ActionFrame::Absolute,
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
                let (mut images, mut proprio, mut state, mut action) =
                    (vec![], vec![], vec![], vec![]);
                for f in r.frames {
                    proprio.push(stats.state.standardize(&f.proprio)?);
                    stats.action.standardize(&f.action)?;
                    state.push(f.proprio);
                    action.push(f.action);
                    images.push(f.images);
                }
                Ok(Episode {
                    id,
                    task,
                    embodiment: e,
                    prompts: task.prompts(),
                    images,
                    proprio,
                    state,
                    action,
                    tokens: Vec::new(),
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

    /// Expresses the action chunks in `frame` ([`ActionFrame`]): under `Relative` each
    /// statistics key's action scale is fitted anew over every window's n-step chunk measured
    /// from that window's last state, so a chunk of `n` steps spans [-1, 1]. Main-robot and
    /// corpus datasets alike; `Absolute` keeps the recorded frame.
    pub fn with_action_frame(mut self, frame: ActionFrame, n: usize) -> Result<Self> {
        if frame == ActionFrame::Absolute {
            return Ok(self);
        }
        let keys: Vec<String> = self.standardizer.embodiments.keys().cloned().collect();
        for key in keys {
            let old = EmbodimentStats { frame, ..self.standardizer.get(&key)?.clone() };
            EmbodimentStats::relative_pairs(&old.embodiment)
                .with_context(|| format!("[train] action_frame = \"relative\" for {key}"))?;
            let mut states: Vec<&[f32]> = Vec::new();
            let mut actions: Vec<Vec<f32>> = Vec::new();
            for ep in self.episodes.iter().filter(|ep| self.stats_key(ep) == key) {
                let len = ep.action.len();
                for t in 0..len {
                    states.push(&ep.state[t]);
                    for f in window(len, t, 1, n).actions {
                        actions.push(old.to_frame(&ep.action[f], &ep.state[t])?);
                    }
                }
            }
            let mut fitted = Standardizer::new(self.standardizer.scope);
            let stats = fitted.fit(
                &key,
                old.embodiment.clone(),
                frame,
                states,
                actions.iter().map(Vec::as_slice),
            )?;
            let stats = EmbodimentStats { state: old.state, ..stats.clone() };
            self.standardizer.embodiments.insert(key, stats);
        }
        Ok(self)
    }

    /// Gives every camera of every frame its frozen-encoder tokens, from `cache` (computed there
    /// when missing), and those of each of the cache's augmented copies; batches then carry
    /// `Camera::Tokens` of each sample's copy.
    pub fn attach_tokens(&mut self, cache: &FeatureCache) -> Result<()> {
        let tokens =
            cache.fill(self.episodes.iter().map(|e| (e.id.as_str(), e.images.as_slice())))?;
        self.episodes.iter_mut().zip(tokens).for_each(|(e, t)| e.tokens = t);
        Ok(())
    }

    /// The width D of the attached tokens, if any.
    pub fn token_dim(&self) -> Option<usize> {
        self.episodes.first()?.tokens.first().and_then(|t| t.dims().last().copied())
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
                    img.write_chw(&mut cam[(i * h + k) * 3 * plane..][..3 * plane]);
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
                let tokens = ep
                    .tokens
                    .get(s.copy)
                    .with_context(|| format!("{}: no tokens of copy {} attached", ep.id, s.copy))?;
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
                    copy: 0,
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
                (
                    self.episodes[self.windows[w].0].id.as_str(),
                    Sample { window: w, prompt: 0, copy: 0 },
                )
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
            let (stats, now) = (self.stats(ep), &ep.state[*win.obs.last().expect("h >= 1")]);
            let scaled = |f: usize| -> Result<Vec<f32>> {
                Ok(stats.action.standardize(&stats.to_frame(&ep.action[f], now)?)?)
            };
            win.obs.iter().for_each(|&f| proprio.extend_from_slice(&ep.proprio[f]));
            for &f in &win.actions {
                action.extend(scaled(f)?);
            }
            pad.extend_from_slice(&win.pad);
            for &f in &win.history {
                history.extend(scaled(f)?);
            }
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
        let cameras = if self.episodes.first().is_some_and(|e| !e.tokens.is_empty()) {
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

#[cfg(test)]
pub(crate) mod tests;
