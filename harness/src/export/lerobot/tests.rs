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
        let dir = std::env::temp_dir().join(format!("tenma-lerobot-demos-{}", std::process::id()));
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
                &crate::workers::Recorder::InProcess,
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
    assert_eq!(ep_tasks, source.iter().map(|e| vec![e.meta.prompt.clone()]).collect::<Vec<_>>());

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
    assert_eq!(i64s(&data["episode_index"]), all().map(|(e, _, _)| e as i64).collect::<Vec<_>>());
    assert_eq!(i64s(&data["frame_index"]), all().map(|(_, k, _)| k as i64).collect::<Vec<_>>());
    assert_eq!(i64s(&data["index"]), (0..frames as i64).collect::<Vec<_>>());
    let task_of =
        |e: usize| prompts.iter().position(|p| *p == source[e].meta.prompt).unwrap() as i64;
    assert_eq!(i64s(&data["task_index"]), all().map(|(e, _, _)| task_of(e)).collect::<Vec<_>>());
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
                files
                    .insert(p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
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
