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
use crate::dataset::read_episode;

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
mod tests {
    use std::io::Cursor;
    use std::sync::OnceLock;

    use polars_arrow::array::{
        Array, BinaryArray, BinaryViewArray, FixedSizeListArray, ListArray, PrimitiveArray,
        StructArray, Utf8Array, Utf8ViewArray,
    };
    use polars_buffer::Buffer;
    use polars_parquet::read::{
        BasicDecompressor, PageReader, column_iter_to_arrays, infer_schema, read_metadata,
    };
    use tasks::task::{TaskName, Variant};

    use super::*;

    /// Real expert demos at 32 px, recorded once for every test here: two pick_cup episodes and
    /// one pour episode (two tasks' prompts).
    fn demos() -> &'static Path {
        static DEMOS: OnceLock<PathBuf> = OnceLock::new();
        DEMOS.get_or_init(|| {
            let dir =
                std::env::temp_dir().join(format!("tenma-lerobot-demos-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let cfg = tasks::EnvConfig::with_image_size(32);
            for (task, n) in [(TaskName::PickCup, 2), (TaskName::Pour, 1)] {
                crate::demos::run(
                    task,
                    Variant::InDistribution,
                    n,
                    0,
                    &cfg,
                    &dir,
                    &crate::demos::Recorder::InProcess,
                )
                .unwrap();
            }
            dir
        })
    }

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tenma-lerobot-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Arrays by column name, one per row group.
    type Columns = BTreeMap<String, Vec<Box<dyn Array>>>;

    /// A parquet file's columns (row groups concatenated) and key-value metadata, read with
    /// polars' parquet reader.
    fn read_parquet(path: &Path) -> (Columns, BTreeMap<String, String>) {
        let bytes = std::fs::read(path).unwrap();
        let meta = read_metadata(&mut Cursor::new(&bytes)).unwrap();
        let schema = infer_schema(&meta).unwrap();
        let mut columns = Columns::new();
        for rg in &meta.row_groups {
            for field in schema.iter_values() {
                let (pages, types): (Vec<_>, Vec<_>) = rg
                    .columns_under_root_iter(&field.name)
                    .unwrap()
                    .map(|m| {
                        let r = m.byte_range();
                        let chunk = Buffer::from(bytes[r.start as usize..r.end as usize].to_vec());
                        let pages = PageReader::new(Cursor::new(chunk), m, vec![], usize::MAX);
                        (
                            BasicDecompressor::new(pages, vec![]),
                            &m.descriptor().descriptor.primitive_type,
                        )
                    })
                    .unzip();
                let (arrays, _) = column_iter_to_arrays(pages, types, field.clone(), None).unwrap();
                columns.entry(field.name.to_string()).or_default().extend(arrays);
            }
        }
        let kv = meta.key_value_metadata.unwrap_or_default();
        (columns, kv.into_iter().map(|k| (k.key, k.value.unwrap_or_default())).collect())
    }

    fn i64s(arrays: &[Box<dyn Array>]) -> Vec<i64> {
        arrays
            .iter()
            .flat_map(|a| {
                a.as_any()
                    .downcast_ref::<PrimitiveArray<i64>>()
                    .unwrap()
                    .values()
                    .iter()
                    .copied()
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    fn f32s(a: &dyn Array) -> Vec<f32> {
        a.as_any()
            .downcast_ref::<PrimitiveArray<f32>>()
            .unwrap()
            .values()
            .iter()
            .copied()
            .collect::<Vec<_>>()
    }

    fn float_rows(arrays: &[Box<dyn Array>]) -> Vec<Vec<f32>> {
        let mut rows = vec![];
        for a in arrays {
            if let Some(l) = a.as_any().downcast_ref::<ListArray<i64>>() {
                rows.extend((0..l.len()).map(|i| f32s(&*l.value(i))));
            } else {
                let l = a.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
                rows.extend((0..l.len()).map(|i| f32s(&*l.value(i))));
            }
        }
        rows
    }

    fn strings(a: &dyn Array) -> Vec<String> {
        match a.as_any().downcast_ref::<Utf8ViewArray>() {
            Some(s) => s.values_iter().map(str::to_string).collect(),
            None => a
                .as_any()
                .downcast_ref::<Utf8Array<i64>>()
                .unwrap()
                .values_iter()
                .map(str::to_string)
                .collect(),
        }
    }

    fn binaries(a: &dyn Array) -> Vec<Vec<u8>> {
        match a.as_any().downcast_ref::<BinaryViewArray>() {
            Some(b) => b.values_iter().map(<[u8]>::to_vec).collect(),
            None => a
                .as_any()
                .downcast_ref::<BinaryArray<i64>>()
                .unwrap()
                .values_iter()
                .map(<[u8]>::to_vec)
                .collect(),
        }
    }

    fn decode_png(bytes: &[u8]) -> Image {
        let mut reader = png::Decoder::new(Cursor::new(bytes)).read_info().unwrap();
        let mut rgb = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut rgb).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        rgb.truncate(info.buffer_size());
        Image { width: info.width as usize, height: info.height as usize, rgb }
    }

    fn read_json(path: &Path) -> Value {
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    #[test]
    fn lerobot_export_holds_the_recorded_episodes_value_for_value() -> Result<()> {
        let files = episode_files(demos())?;
        let source: Vec<EpisodeRecord> =
            files.iter().map(|f| read_episode(f)).collect::<Result<_>>()?;
        assert!(source.len() >= 2, "{} episodes recorded", source.len());
        let root = temp("values");
        let out = root.join("dataset");
        let summary = export(demos(), &out, None)?;
        let frames: usize = source.iter().map(|e| e.frames.len()).sum();
        assert_eq!((summary.episodes, summary.frames), (source.len(), frames));

        let info = read_json(&out.join("meta/info.json"));
        let meta = &source[0].meta;
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(info["fps"], 10);
        assert_eq!(info["robot_type"], meta.embodiment.as_str());
        assert_eq!(info["total_episodes"], source.len());
        assert_eq!(info["total_frames"], frames);
        assert_eq!(info["data_path"], DATA_PATH);
        assert_eq!(info["splits"]["train"], format!("0:{}", source.len()));
        let features = info["features"].as_object().unwrap();
        assert_eq!(features[STATE]["shape"], json!([meta.proprio_names.len()]));
        assert_eq!(features[STATE]["names"], json!(meta.proprio_names));
        assert_eq!(features[ACTION]["names"], json!(meta.action_names));
        for camera in &meta.cameras {
            let f = &features[&format!("{IMAGE_PREFIX}{camera}")];
            assert_eq!((&f["dtype"], &f["shape"]), (&json!("image"), &json!([32, 32, 3])));
        }

        // Tasks: the prompts in order of first use, as a pandas index.
        let mut prompts: Vec<String> = vec![];
        for e in &source {
            if !prompts.contains(&e.meta.prompt) {
                prompts.push(e.meta.prompt.clone());
            }
        }
        assert_eq!(info["total_tasks"], prompts.len());
        let (tasks, kv) = read_parquet(&out.join("meta/tasks.parquet"));
        assert_eq!(strings(&*tasks["task"][0]), prompts);
        assert_eq!(i64s(&tasks["task_index"]), (0..prompts.len() as i64).collect::<Vec<_>>());
        let pandas: Value = serde_json::from_str(&kv["pandas"])?;
        assert_eq!(pandas["index_columns"], json!(["task"]));

        // Episodes: boundaries, lengths, task strings, where their frames are.
        let (eps, _) = read_parquet(&out.join("meta/episodes/chunk-000/file-000.parquet"));
        let lengths: Vec<i64> = source.iter().map(|e| e.frames.len() as i64).collect();
        let starts: Vec<i64> = lengths
            .iter()
            .scan(0, |s, n| {
                *s += n;
                Some(*s - n)
            })
            .collect();
        assert_eq!(i64s(&eps["length"]), lengths);
        assert_eq!(i64s(&eps["dataset_from_index"]), starts);
        assert_eq!(
            i64s(&eps["dataset_to_index"]),
            starts.iter().zip(&lengths).map(|(s, n)| s + n).collect::<Vec<_>>()
        );
        assert_eq!(i64s(&eps["data/file_index"]), vec![0; source.len()]);
        let l = eps["tasks"][0].as_any().downcast_ref::<ListArray<i64>>().unwrap();
        let ep_tasks: Vec<Vec<String>> = (0..l.len()).map(|i| strings(&*l.value(i))).collect();
        assert_eq!(
            ep_tasks,
            source.iter().map(|e| vec![e.meta.prompt.clone()]).collect::<Vec<_>>()
        );

        // Frames: every value as recorded, every image pixel for pixel.
        let (data, kv) = read_parquet(&out.join("data/chunk-000/file-000.parquet"));
        let hf: Value = serde_json::from_str(&kv["huggingface"])?;
        assert_eq!(
            hf["info"]["features"][format!("{IMAGE_PREFIX}{}", meta.cameras[0])]["_type"],
            "Image"
        );
        let all = || {
            source
                .iter()
                .enumerate()
                .flat_map(|(e, ep)| ep.frames.iter().enumerate().map(move |(k, f)| (e, k, f)))
        };
        assert_eq!(
            float_rows(&data[STATE]),
            all().map(|(_, _, f)| f.proprio.clone()).collect::<Vec<_>>()
        );
        assert_eq!(
            float_rows(&data[ACTION]),
            all().map(|(_, _, f)| f.action.clone()).collect::<Vec<_>>()
        );
        assert_eq!(
            i64s(&data["episode_index"]),
            all().map(|(e, _, _)| e as i64).collect::<Vec<_>>()
        );
        assert_eq!(i64s(&data["frame_index"]), all().map(|(_, k, _)| k as i64).collect::<Vec<_>>());
        assert_eq!(i64s(&data["index"]), (0..frames as i64).collect::<Vec<_>>());
        let task_of =
            |e: usize| prompts.iter().position(|p| *p == source[e].meta.prompt).unwrap() as i64;
        assert_eq!(
            i64s(&data["task_index"]),
            all().map(|(e, _, _)| task_of(e)).collect::<Vec<_>>()
        );
        let times: Vec<f32> = data["timestamp"].iter().flat_map(|a| f32s(&**a)).collect();
        assert_eq!(times, all().map(|(_, k, _)| k as f32 / 10.0).collect::<Vec<_>>());
        for (c, camera) in meta.cameras.iter().enumerate() {
            let cells = &data[&format!("{IMAGE_PREFIX}{camera}")];
            let mut images = vec![];
            let mut paths = vec![];
            for a in cells {
                let s = a.as_any().downcast_ref::<StructArray>().unwrap();
                images.extend(binaries(&*s.values()[0]).iter().map(|b| decode_png(b)));
                paths.extend(strings(&*s.values()[1]));
            }
            assert_eq!(images.len(), frames);
            assert!(
                images.iter().zip(all()).all(|(i, (_, _, f))| *i == f.images[c]),
                "{camera}: pixels differ"
            );
            assert_eq!(paths[1], "frame-000001.png");
        }

        let stats = read_json(&out.join("meta/stats.json"));
        assert_eq!(stats[STATE]["count"], json!([frames]));
        let max0 = all().map(|(_, _, f)| f64::from(f.proprio[0])).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(stats[STATE]["max"][0], max0);
        assert_eq!(stats["index"]["max"], json!([(frames - 1) as f64]));
        let image_stats = &stats[&format!("{IMAGE_PREFIX}{}", meta.cameras[0])];
        let sampled: usize = source.iter().map(|e| sample_indices(e.frames.len()).len()).sum();
        assert_eq!(image_stats["count"], json!([sampled]));
        assert_eq!(image_stats["mean"].as_array().unwrap().len(), 3);
        std::fs::remove_dir_all(root)?;
        Ok(())
    }

    #[test]
    fn lerobot_export_rolls_data_files_over_at_the_size_limit() -> Result<()> {
        let files = episode_files(demos())?;
        let root = temp("rollover");
        // A 1-byte limit: every episode closes its file, as 100 MB of episodes would.
        let summary = write_dataset(&files, &root, None, 1)?;
        let (eps, _) = read_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"));
        let n = files.len() as i64;
        assert_eq!(i64s(&eps["data/file_index"]), (0..n).collect::<Vec<_>>());
        assert_eq!(i64s(&eps["data/chunk_index"]), vec![0; files.len()]);
        let mut from = 0;
        for (e, len) in i64s(&eps["length"]).into_iter().enumerate() {
            let (data, _) = read_parquet(&root.join(format!("data/chunk-000/file-{e:03}.parquet")));
            assert_eq!(i64s(&data["index"]), (from..from + len).collect::<Vec<_>>());
            from += len;
        }
        assert_eq!(from as usize, summary.frames);
        // The file opened after the last episode stays unwritten.
        let names = std::fs::read_dir(root.join("data/chunk-000"))?.count();
        assert_eq!(names, files.len());
        std::fs::remove_dir_all(root)?;
        Ok(())
    }

    /// All files under `dir`, relative, with their bytes.
    fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
        let mut files = BTreeMap::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    files.insert(
                        p.strip_prefix(dir).unwrap().to_path_buf(),
                        std::fs::read(&p).unwrap(),
                    );
                }
            }
        }
        files
    }

    #[test]
    fn lerobot_export_is_deterministic_and_refuses_bad_input() -> Result<()> {
        let root = temp("again");
        let (a, b) = (root.join("a"), root.join("b"));
        export(demos(), &a, None)?;
        // An existing empty folder is taken.
        std::fs::create_dir(&b)?;
        export(demos(), &b, None)?;
        let (ta, tb) = (tree(&a), tree(&b));
        assert!(ta.contains_key(Path::new("data/chunk-000/file-000.parquet")), "{:?}", ta.keys());
        assert_eq!(ta.len(), 5, "{:?}", ta.keys());
        assert!(ta == tb, "two exports of the same demos differ");

        let err = |r: Result<Summary>| format!("{:#}", r.unwrap_err());
        let e = err(export(demos(), &a, None));
        assert!(e.contains("is not empty") && e.contains(&a.display().to_string()), "{e}");
        let missing = root.join("missing");
        let e = err(export(&missing, &root.join("c"), None));
        assert!(e.contains(&missing.display().to_string()), "{e}");
        let empty = root.join("empty");
        std::fs::create_dir(&empty)?;
        assert!(err(export(&empty, &root.join("c"), None)).contains("no *.mcap episodes"));
        let e = err(export(demos(), &root.join("c"), Some(30)));
        assert!(e.contains("--fps 30") && e.contains("10 Hz"), "{e}");
        // A corrupt episode is named, and no partial dataset is left behind.
        let bad = root.join("bad");
        std::fs::create_dir(&bad)?;
        let first = &episode_files(demos())?[0];
        std::fs::copy(first, bad.join("a.mcap"))?;
        std::fs::write(bad.join("b.mcap"), b"not an mcap")?;
        let e = err(export(&bad, &root.join("c"), None));
        assert!(e.contains(&bad.join("b.mcap").display().to_string()), "{e}");
        let left: Vec<_> = std::fs::read_dir(&root)?.map(|e| e.unwrap().file_name()).collect();
        assert!(left.iter().all(|n| !n.to_string_lossy().starts_with('c')), "{left:?}");
        std::fs::remove_dir_all(root)?;
        Ok(())
    }
}
