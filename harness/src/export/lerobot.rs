//! `tenma export lerobot`: recorded MCAP episodes as a LeRobotDataset v3.0 folder, the layout
//! LeRobot 0.4.4's `LeRobotDataset(repo_id, root=...)` opens:
//!
//! ```text
//! meta/info.json                          features, counts, fps, path templates
//! meta/stats.json                         per-feature statistics (see `stats`)
//! meta/tasks.parquet                      prompt -> task_index (a pandas index)
//! meta/episodes/chunk-000/file-000.parquet one row per episode: length, tasks, frame range, file
//! data/chunk-000/file-000.parquet          one row per frame; cameras as embedded PNG images
//! ```
//!
//! Episodes are taken in file-name order and tasks numbered in order of first use, so the same
//! input always gives the same bytes. Images go into the data parquet (LeRobot's `image` dtype)
//! rather than videos: no encoder is needed and pixels come back exactly.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde_json::{Value, json};
use tasks::{EpisodeRecord, Image};

use super::parquet::{Column, TableWriter};
use super::stats::{Moments, sample_indices};
use crate::episodes::read_episode;

/// The format version LeRobot checks before loading (`CODEBASE_VERSION`).
const CODEBASE_VERSION: &str = "v3.0";
/// LeRobot's defaults: files per chunk folder, and the size after which a data file is closed.
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_SIZE_IN_MB: u64 = 100;
const VIDEO_FILE_SIZE_IN_MB: u64 = 200;
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const STATE: &str = "observation.state";
const ACTION: &str = "action";
const IMAGE_PREFIX: &str = "observation.images.";

/// What an export wrote.
#[derive(Debug)]
pub struct Summary {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
}

/// Exports every `*.mcap` episode in `demos` to a new dataset folder `out`, declared at `fps`
/// (default: the episodes' control rate). `out` is assembled in a sibling `<out>.tmp-<pid>` and
/// renamed when whole, so an interrupted export leaves no half dataset under its name.
pub fn export(demos: &Path, out: &Path, fps: Option<u32>) -> Result<Summary> {
    refuse_non_empty(out)?;
    let files = episode_files(demos)?;
    let name =
        out.file_name().with_context(|| format!("--out {} has no folder name", out.display()))?;
    let tmp = out.with_file_name(format!("{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    if tmp.exists() {
        // Left by an earlier run of a process with our id; nothing else writes there.
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    let written =
        write_dataset(&files, &tmp, fps, DATA_FILE_SIZE_IN_MB << 20).and_then(|summary| {
            std::fs::rename(&tmp, out)
                .with_context(|| format!("renaming {} to {}", tmp.display(), out.display()))?;
            Ok(summary)
        });
    if written.is_err() {
        // The partial folder is garbage whatever failed; the first error is the one to report.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written.with_context(|| format!("exporting {} to {}", demos.display(), out.display()))
}

fn refuse_non_empty(out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    let mut entries = std::fs::read_dir(out)
        .with_context(|| format!("--out {} exists and is not a readable folder", out.display()))?;
    ensure!(
        entries.next().is_none(),
        "--out {} exists and is not empty: give a new folder, or remove it to export again",
        out.display()
    );
    Ok(())
}

/// The `*.mcap` files of `dir`, sorted by name.
fn episode_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading --demos folder {}", dir.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()
        .with_context(|| format!("listing {}", dir.display()))?;
    files.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    files.sort();
    ensure!(
        !files.is_empty(),
        "no *.mcap episodes in --demos {} (record some with `tenma demos --out {0}`)",
        dir.display()
    );
    Ok(files)
}

/// What every episode of one dataset must share: LeRobot declares shapes and names once.
#[derive(Debug, PartialEq)]
struct Layout {
    embodiment: String,
    control_hz: f64,
    cameras: Vec<String>,
    /// (height, width) per camera.
    image_sizes: Vec<(usize, usize)>,
    proprio_names: Vec<String>,
    action_names: Vec<String>,
}

impl Layout {
    fn of(ep: &EpisodeRecord) -> Self {
        let meta = &ep.meta;
        let image_sizes = match ep.frames.first() {
            Some(f) => f.images.iter().map(|i| (i.height, i.width)).collect(),
            None => vec![],
        };
        Layout {
            embodiment: meta.embodiment.clone(),
            control_hz: meta.control_hz,
            cameras: meta.cameras.clone(),
            image_sizes,
            proprio_names: meta.proprio_names.clone(),
            action_names: meta.action_names.clone(),
        }
    }

    /// The declared frame rate: `--fps` or the control rate, which LeRobot needs whole.
    fn fps(&self, fps: Option<u32>) -> Result<u32> {
        let whole = (self.control_hz.fract() == 0.0 && self.control_hz >= 1.0)
            .then_some(self.control_hz as u32);
        match (fps, whole) {
            (Some(f), Some(w)) if f != w => bail!(
                "--fps {f}, but the episodes were recorded at {w} Hz: timestamps (frame / fps) \
                 would not be the recorded times; leave --fps out"
            ),
            (Some(0), _) => bail!("--fps 0: give a positive frame rate"),
            (Some(f), _) | (None, Some(f)) => Ok(f),
            (None, None) => bail!(
                "the episodes' control rate {} Hz is not a whole number, which LeRobot's fps must \
                 be: give --fps N",
                self.control_hz
            ),
        }
    }

    /// LeRobot's `features`: dtype, shape and names of every column of the data parquet.
    fn features(&self) -> Value {
        let mut f = BTreeMap::new();
        f.insert(
            STATE.to_string(),
            json!({"dtype": "float32", "shape": [self.proprio_names.len()], "names": self.proprio_names}),
        );
        f.insert(
            ACTION.to_string(),
            json!({"dtype": "float32", "shape": [self.action_names.len()], "names": self.action_names}),
        );
        for (camera, (h, w)) in self.cameras.iter().zip(&self.image_sizes) {
            f.insert(
                format!("{IMAGE_PREFIX}{camera}"),
                json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}),
            );
        }
        for (key, dtype) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ] {
            f.insert(key.to_string(), json!({"dtype": dtype, "shape": [1], "names": null}));
        }
        json!(f)
    }
}

/// Checks an episode against the dataset's layout (the first episode's), naming what differs.
fn check_episode(path: &Path, ep: &EpisodeRecord, layout: &Layout) -> Result<()> {
    let at = || format!("episode {}", path.display());
    ensure!(!ep.frames.is_empty(), "{}: no frames (LeRobot episodes hold at least one)", at());
    let own = Layout::of(ep);
    ensure!(
        own == *layout,
        "{}: its layout {own:?} differs from the first episode's {layout:?}; export episodes of \
         one robot, camera set and image size together",
        at()
    );
    ensure!(
        !layout.proprio_names.is_empty() && !layout.action_names.is_empty(),
        "{}: no proprio or action names",
        at()
    );
    for (k, frame) in ep.frames.iter().enumerate() {
        let sizes: Vec<_> = frame.images.iter().map(|i| (i.height, i.width)).collect();
        ensure!(
            sizes == layout.image_sizes,
            "{}: frame {k} has image sizes {sizes:?}, frame 0 {:?}",
            at(),
            layout.image_sizes
        );
        ensure!(
            frame.proprio.len() == layout.proprio_names.len()
                && frame.action.len() == layout.action_names.len(),
            "{}: frame {k} has {} proprio and {} action values for {} and {} names",
            at(),
            frame.proprio.len(),
            frame.action.len(),
            layout.proprio_names.len(),
            layout.action_names.len()
        );
    }
    Ok(())
}

/// One row of `meta/episodes`.
struct EpisodeRow {
    task: String,
    length: usize,
    from: usize,
    chunk: usize,
    file: usize,
}

/// Running state of an export: where frames go and what the metadata will say.
struct Dataset {
    root: PathBuf,
    fps: u32,
    layout: Layout,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRow>,
    frames: usize,
    /// The open data file and its (chunk, file) index.
    data: TableWriter,
    chunk: usize,
    file: usize,
    /// The size at which a data file is closed after its current episode.
    file_bytes: u64,
    state: Moments,
    action: Moments,
    images: Vec<Moments>,
    /// timestamp, frame_index, episode_index, index, task_index.
    scalars: [Moments; 5],
}

fn data_file(root: &Path, chunk: usize, file: usize) -> Result<TableWriter> {
    let dir = root.join(format!("data/chunk-{chunk:03}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(TableWriter::new(&dir.join(format!("file-{file:03}.parquet"))))
}

fn png(image: &Image) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut bytes, image.width as u32, image.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&image.rgb)?;
    Ok(bytes)
}

impl Dataset {
    fn new(root: &Path, first: &EpisodeRecord, fps: Option<u32>, file_bytes: u64) -> Result<Self> {
        let layout = Layout::of(first);
        let fps = layout.fps(fps)?;
        Ok(Dataset {
            root: root.to_path_buf(),
            fps,
            data: data_file(root, 0, 0)?,
            file_bytes,
            chunk: 0,
            file: 0,
            state: Moments::new(layout.proprio_names.len()),
            action: Moments::new(layout.action_names.len()),
            images: layout.cameras.iter().map(|_| Moments::new(3)).collect(),
            scalars: std::array::from_fn(|_| Moments::new(1)),
            layout,
            tasks: vec![],
            episodes: vec![],
            frames: 0,
        })
    }

    /// Appends one episode as a row group of the current data file.
    fn add(&mut self, path: &Path, ep: &EpisodeRecord) -> Result<()> {
        check_episode(path, ep, &self.layout)?;
        let task_index = match self.tasks.iter().position(|t| *t == ep.meta.prompt) {
            Some(i) => i,
            None => {
                self.tasks.push(ep.meta.prompt.clone());
                self.tasks.len() - 1
            }
        };
        let episode_index = self.episodes.len();
        let n = ep.frames.len();
        let from = self.frames;
        let timestamps: Vec<f32> =
            (0..n).map(|k| (k as f64 / f64::from(self.fps)) as f32).collect();

        let mut columns = vec![
            Column::f32_rows(
                STATE,
                self.layout.proprio_names.len(),
                ep.frames.iter().flat_map(|f| f.proprio.iter().copied()).collect(),
            ),
            Column::f32_rows(
                ACTION,
                self.layout.action_names.len(),
                ep.frames.iter().flat_map(|f| f.action.iter().copied()).collect(),
            ),
        ];
        for (c, camera) in self.layout.cameras.iter().enumerate() {
            let pngs = ep
                .frames
                .par_iter()
                .map(|f| png(&f.images[c]))
                .collect::<Result<Vec<_>>>()
                .with_context(|| format!("encoding {}'s camera {camera} as PNG", path.display()))?;
            // The file name `datasets` keeps for an embedded image: LeRobot's frame file name.
            let paths: Vec<String> = (0..n).map(|k| format!("frame-{k:06}.png")).collect();
            columns.push(Column::images(&format!("{IMAGE_PREFIX}{camera}"), &pngs, &paths)?);
            let sampled = sample_indices(n);
            let mut channels = vec![vec![]; 3];
            for &k in &sampled {
                for px in ep.frames[k].images[c].rgb.chunks_exact(3) {
                    for (channel, &v) in channels.iter_mut().zip(px) {
                        channel.push(f64::from(v));
                    }
                }
            }
            self.images[c].add_episode(&channels, sampled.len() as u64);
        }
        let ints = |f: &dyn Fn(usize) -> usize| (0..n).map(|k| f(k) as i64).collect::<Vec<_>>();
        let scalar_columns: [(&str, Vec<f64>); 5] = [
            ("timestamp", timestamps.iter().map(|&t| f64::from(t)).collect()),
            ("frame_index", (0..n).map(|k| k as f64).collect()),
            ("episode_index", vec![episode_index as f64; n]),
            ("index", (from..from + n).map(|i| i as f64).collect()),
            ("task_index", vec![task_index as f64; n]),
        ];
        columns.push(Column::f32("timestamp", timestamps));
        columns.push(Column::i64("frame_index", ints(&|k| k)));
        columns.push(Column::i64("episode_index", ints(&|_| episode_index)));
        columns.push(Column::i64("index", ints(&|k| from + k)));
        columns.push(Column::i64("task_index", ints(&|_| task_index)));
        self.data.write(columns)?;

        // Per dimension, this episode's values (LeRobot's statistics are per episode, pooled).
        let dims = |values: &dyn Fn(&tasks::Frame) -> &[f32], width: usize| -> Vec<Vec<f64>> {
            (0..width)
                .map(|d| ep.frames.iter().map(|f| f64::from(values(f)[d])).collect())
                .collect()
        };
        let (p, a) = (self.layout.proprio_names.len(), self.layout.action_names.len());
        self.state.add_episode(&dims(&|f| f.proprio.as_slice(), p), n as u64);
        self.action.add_episode(&dims(&|f| f.action.as_slice(), a), n as u64);
        for (m, (_, values)) in self.scalars.iter_mut().zip(scalar_columns) {
            m.add_episode(&[values], n as u64);
        }
        self.episodes.push(EpisodeRow {
            task: ep.meta.prompt.clone(),
            length: n,
            from,
            chunk: self.chunk,
            file: self.file,
        });
        self.frames += n;
        if self.data.bytes() >= self.file_bytes {
            self.next_data_file()?;
        }
        Ok(())
    }

    /// Closes the data file at LeRobot's size limit and opens the next (a new chunk folder every
    /// `CHUNKS_SIZE` files, as `update_chunk_file_indices` counts).
    fn next_data_file(&mut self) -> Result<()> {
        (self.chunk, self.file) = if self.file == CHUNKS_SIZE - 1 {
            (self.chunk + 1, 0)
        } else {
            (self.chunk, self.file + 1)
        };
        let full = std::mem::replace(&mut self.data, data_file(&self.root, self.chunk, self.file)?);
        full.finish(vec![self.hf_features()])
    }

    /// The `huggingface` schema metadata `datasets` reads the data file's feature types from.
    fn hf_features(&self) -> (String, String) {
        let list = |n: usize| json!({"_type": "List", "feature": {"dtype": "float32", "_type": "Value"}, "length": n});
        let mut f = BTreeMap::new();
        f.insert(STATE.to_string(), list(self.layout.proprio_names.len()));
        f.insert(ACTION.to_string(), list(self.layout.action_names.len()));
        for camera in &self.layout.cameras {
            f.insert(format!("{IMAGE_PREFIX}{camera}"), json!({"_type": "Image"}));
        }
        f.insert("timestamp".into(), json!({"dtype": "float32", "_type": "Value"}));
        for key in ["frame_index", "episode_index", "index", "task_index"] {
            f.insert(key.into(), json!({"dtype": "int64", "_type": "Value"}));
        }
        ("huggingface".into(), json!({"info": {"features": f}}).to_string())
    }

    /// Closes the data file and writes the four metadata files.
    fn finish(self) -> Result<Summary> {
        let hf = self.hf_features();
        let (last_rows_empty, data) = (self.data.bytes() == 0, self.data);
        if last_rows_empty {
            // Rolled over after the last episode: the new file has no rows and is not written.
            let dir = self.root.join(format!("data/chunk-{:03}", self.chunk));
            if std::fs::read_dir(&dir).is_ok_and(|mut d| d.next().is_none()) {
                std::fs::remove_dir(&dir).with_context(|| format!("removing {}", dir.display()))?;
            }
        } else {
            data.finish(vec![hf])?;
        }
        let meta = self.root.join("meta");
        std::fs::create_dir_all(meta.join("episodes/chunk-000"))
            .with_context(|| format!("creating {}", meta.display()))?;

        // tasks.parquet: LeRobot reads it with pandas and looks prompts up by index.
        let mut tasks = TableWriter::new(&meta.join("tasks.parquet"));
        tasks.write(vec![
            Column::i64("task_index", (0..self.tasks.len() as i64).collect()),
            Column::strings("task", &self.tasks),
        ])?;
        tasks.finish(vec![pandas_index("task", "task_index")])?;

        let rows = &self.episodes;
        let ints =
            |f: &dyn Fn(&EpisodeRow) -> usize| rows.iter().map(|r| f(r) as i64).collect::<Vec<_>>();
        let mut episodes = TableWriter::new(&meta.join("episodes/chunk-000/file-000.parquet"));
        episodes.write(vec![
            Column::i64("episode_index", (0..rows.len() as i64).collect()),
            Column::string_lists(
                "tasks",
                &rows.iter().map(|r| vec![r.task.clone()]).collect::<Vec<_>>(),
            )?,
            Column::i64("length", ints(&|r| r.length)),
            Column::i64("data/chunk_index", ints(&|r| r.chunk)),
            Column::i64("data/file_index", ints(&|r| r.file)),
            Column::i64("dataset_from_index", ints(&|r| r.from)),
            Column::i64("dataset_to_index", ints(&|r| r.from + r.length)),
            Column::i64("meta/episodes/chunk_index", vec![0; rows.len()]),
            Column::i64("meta/episodes/file_index", vec![0; rows.len()]),
        ])?;
        episodes.finish(vec![])?;

        let mut stats = BTreeMap::new();
        stats.insert(STATE.to_string(), self.state.to_json());
        stats.insert(ACTION.to_string(), self.action.to_json());
        for (camera, m) in self.layout.cameras.iter().zip(&self.images) {
            stats.insert(format!("{IMAGE_PREFIX}{camera}"), m.to_image_json());
        }
        for (key, m) in ["timestamp", "frame_index", "episode_index", "index", "task_index"]
            .iter()
            .zip(&self.scalars)
        {
            stats.insert(key.to_string(), m.to_json());
        }
        write_json(&meta.join("stats.json"), &json!(stats))?;

        let info = json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.layout.embodiment,
            "total_episodes": rows.len(),
            "total_frames": self.frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILE_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": format!("0:{}", rows.len())},
            "data_path": DATA_PATH,
            "video_path": null,
            "features": self.layout.features(),
        });
        write_json(&meta.join("info.json"), &info)?;
        Ok(Summary { episodes: rows.len(), frames: self.frames, tasks: self.tasks.len() })
    }
}

/// The `pandas` schema metadata that makes `pd.read_parquet` restore `index` as the frame's
/// index, as pandas' own `to_parquet` of LeRobot's tasks frame records it.
fn pandas_index(index: &str, column: &str) -> (String, String) {
    let col = |name: &str, pandas_type: &str, numpy_type: &str| json!({"name": name, "field_name": name, "pandas_type": pandas_type, "numpy_type": numpy_type, "metadata": null});
    let meta = json!({
        "index_columns": [index],
        "column_indexes": [],
        "columns": [col(column, "int64", "int64"), col(index, "unicode", "object")],
        "creator": {"library": "tenma", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.0.0",
    });
    ("pandas".into(), meta.to_string())
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let mut text = serde_json::to_string_pretty(value)?;
    text.push('\n');
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Reads the episodes one at a time (a dataset can exceed memory) into a dataset at `root`,
/// starting a new data file once one holds `file_bytes`.
fn write_dataset(
    files: &[PathBuf],
    root: &Path,
    fps: Option<u32>,
    file_bytes: u64,
) -> Result<Summary> {
    std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
    let bar = ProgressBar::new(files.len() as u64).with_style(
        ProgressStyle::with_template(
            "export lerobot [{bar:30}] {pos}/{len} episodes {elapsed} eta {eta}",
        )
        .expect("valid template"),
    );
    let (first, rest) = files.split_first().expect("episode_files returns at least one");
    let ep = read_episode(first)?;
    // The first episode sets the layout every other one must share.
    let mut dataset = Dataset::new(root, &ep, fps, file_bytes)
        .with_context(|| format!("episode {}", first.display()))?;
    dataset.add(first, &ep)?;
    bar.inc(1);
    for path in rest {
        dataset.add(path, &read_episode(path)?)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    dataset.finish()
}

#[cfg(test)]
mod tests;
