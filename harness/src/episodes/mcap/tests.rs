use std::process::Command;

use super::*;

fn image(width: usize, height: usize, seed: u8) -> Image {
    Image {
        width,
        height,
        rgb: (0..3 * width * height)
            .map(|i| (i as u8).wrapping_mul(7).wrapping_add(seed))
            .collect(),
    }
}

fn episode(cameras: &[&str], width: usize, height: usize, frames: usize) -> EpisodeRecord {
    let meta = EpisodeMeta {
        task: "peg_insert".into(),
        variant: "default".into(),
        seed: u64::MAX - 3,
        embodiment: "bimanual_fr5".into(),
        prompt: "put the peg in the hole, \"gently\"".into(),
        control_hz: 12.5,
        action_mode: "ee_delta".into(),
        cameras: cameras.iter().map(|c| c.to_string()).collect(),
        proprio_names: vec!["left/j1".into(), "left/j2".into(), "right,j1".into()],
        action_names: vec!["dx".into(), "dy".into()],
        success: true,
    };
    let frames = (0..frames)
        .map(|k| Frame {
            // What a fixed-rate recorder produces; times are stored to the nanosecond.
            time: k as f64 / meta.control_hz,
            images: (0..cameras.len()).map(|c| image(width, height, (10 * c + k) as u8)).collect(),
            proprio: vec![k as f32 * 0.1, -1.5e-7, f32::MAX],
            action: vec![0.25, -(k as f32) / 3.0],
        })
        .collect();
    EpisodeRecord { meta, frames }
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("tenma-mcap-{name}-{}", std::process::id()));
    fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn mcap_roundtrip_gives_equal_record() {
    let dir = temp_dir("roundtrip");
    let path = dir.join("ep.mcap");
    let ep = episode(&["a", "b"], 8, 6, 5);
    write_episode(&path, &ep).unwrap();
    assert_eq!(read_episode(&path).unwrap(), ep);
    // Only the final file is left behind.
    assert_eq!(fs::read_dir(&dir).unwrap().count(), 1);

    let empty = EpisodeRecord { frames: vec![], ..ep };
    write_episode(&path, &empty).unwrap();
    assert_eq!(read_episode(&path).unwrap(), empty);
    fs::remove_dir_all(dir).unwrap();
}

#[test]
fn mcap_roundtrip_message_counts_per_channel() {
    let dir = temp_dir("counts");
    let path = dir.join("ep.mcap");
    write_episode(&path, &episode(&["a", "b"], 8, 6, 5)).unwrap();
    let bytes = fs::read(&path).unwrap();
    let summary = ::mcap::Summary::read(&bytes).unwrap().expect("a summary section");
    let stats = summary.stats.as_ref().expect("statistics");
    let mut counts: Vec<(String, u64)> = stats
        .channel_message_counts
        .iter()
        .map(|(id, n)| (summary.channels[id].topic.clone(), *n))
        .collect();
    counts.sort();
    let expected = [("/action", 5), ("/camera/a", 5), ("/camera/b", 5), ("/proprio", 5)];
    assert_eq!(counts, expected.map(|(t, n)| (t.to_string(), n)));
    assert_eq!(summary.metadata_indexes.len(), 1);
    fs::remove_dir_all(dir).unwrap();
}

#[test]
fn mcap_roundtrip_truncated_file_is_an_error_naming_it() {
    let dir = temp_dir("truncated");
    let path = dir.join("ep.mcap");
    write_episode(&path, &episode(&["a", "b"], 8, 6, 5)).unwrap();
    let bytes = fs::read(&path).unwrap();
    for cut in [0, 7, 100, bytes.len() / 2, bytes.len() - 1] {
        fs::write(&path, &bytes[..cut]).unwrap();
        let err = format!("{:#}", read_episode(&path).unwrap_err());
        assert!(err.contains(&path.display().to_string()), "cut at {cut}: {err}");
    }
    // A flipped byte inside an image fails the chunk CRC rather than returning wrong pixels.
    let mut corrupt = bytes.clone();
    corrupt[bytes.len() / 3] ^= 0xff;
    fs::write(&path, &corrupt).unwrap();
    assert!(read_episode(&path).is_err());
    fs::remove_dir_all(dir).unwrap();
}

/// An MCAP with our cameras and metadata, and `/action` only if `action_schema` is given.
fn write_partial(path: &Path, action_schema: Option<&str>) {
    let ep = episode(&["a"], 8, 6, 0);
    let mut w = WriteOptions::new().create(BufWriter::new(File::create(path).unwrap())).unwrap();
    let image = w.add_schema(IMAGE_SCHEMA, SCHEMA_ENCODING, IMAGE_DEF.as_bytes()).unwrap();
    let joints =
        w.add_schema(JOINT_STATE_SCHEMA, SCHEMA_ENCODING, JOINT_STATE_DEF.as_bytes()).unwrap();
    w.add_channel(image, "/camera/a", MESSAGE_ENCODING, &BTreeMap::new()).unwrap();
    w.add_channel(joints, PROPRIO_TOPIC, MESSAGE_ENCODING, &BTreeMap::new()).unwrap();
    if let Some(name) = action_schema {
        let schema = w.add_schema(name, SCHEMA_ENCODING, b"float64 x\n").unwrap();
        w.add_channel(schema, ACTION_TOPIC, MESSAGE_ENCODING, &BTreeMap::new()).unwrap();
    }
    w.write_metadata(&Metadata { name: METADATA_NAME.into(), metadata: meta_to_strings(&ep.meta) })
        .unwrap();
    w.finish().unwrap();
}

#[test]
fn mcap_roundtrip_names_missing_channel_and_wrong_schema() {
    let dir = temp_dir("channels");
    let path = dir.join("ep.mcap");
    write_partial(&path, None);
    let err = format!("{:#}", read_episode(&path).unwrap_err());
    assert!(
        err.contains(&path.display().to_string()) && err.contains("missing channel /action"),
        "{err}"
    );
    write_partial(&path, Some("std_msgs/msg/Float64"));
    let err = format!("{:#}", read_episode(&path).unwrap_err());
    assert!(err.contains("/action has schema \"std_msgs/msg/Float64\""), "{err}");
    fs::remove_dir_all(dir).unwrap();
}

#[test]
fn mcap_roundtrip_rejects_mismatched_episode_without_leaving_files() {
    let dir = temp_dir("invalid");
    let path = dir.join("ep.mcap");
    let mut ep = episode(&["a", "b"], 8, 6, 3);
    ep.frames[2].proprio.pop();
    let err = format!("{:#}", write_episode(&path, &ep).unwrap_err());
    assert!(err.contains("frame 2") && err.contains("proprio"), "{err}");
    assert_eq!(fs::read_dir(&dir).unwrap().count(), 0);
    fs::remove_dir_all(dir).unwrap();
}

#[test]
fn mcap_roundtrip_cdr_layout_and_errors() {
    let stamp = Stamp { ns: 1_500_000_000 };
    let data = encode_joint_state(stamp, &["joint".into()], &[2.0]);
    // header | sec 1 | nanosec | frame_id "" + pad | 1 name: "joint\0" + pad | 1 position: pad, 2.0 | 0 | 0
    let mut expected = vec![0, 1, 0, 0, 1, 0, 0, 0, 0x00, 0x65, 0xcd, 0x1d, 1, 0, 0, 0, 0, 0, 0, 0];
    expected.extend([1, 0, 0, 0, 6, 0, 0, 0, b'j', b'o', b'i', b'n', b't', 0, 0, 0]);
    expected.extend([1, 0, 0, 0, 0, 0, 0, 0]);
    expected.extend(2.0f64.to_le_bytes());
    expected.extend([0, 0, 0, 0, 0, 0, 0, 0]);
    assert_eq!(data, expected);
    let js = decode_joint_state(&data).unwrap();
    assert_eq!(
        (js.stamp, js.names.as_slice(), js.positions.as_slice()),
        (stamp, &["joint".to_string()][..], &[2.0][..])
    );
    for cut in 0..data.len() {
        assert!(decode_joint_state(&data[..cut]).is_err(), "cut at {cut}");
    }
    let mut huge = data.clone();
    huge[20..24].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(format!("{:#}", decode_joint_state(&huge).unwrap_err()).contains("name"));
}

#[test]
fn mcap_roundtrip_size_per_frame_is_near_raw_pixels() {
    let dir = temp_dir("size");
    let path = dir.join("ep.mcap");
    let frames = 20;
    write_episode(&path, &episode(&["a", "b", "c", "d"], 96, 96, frames)).unwrap();
    let per_frame = fs::metadata(&path).unwrap().len() as f64 / frames as f64;
    let raw = (4 * 96 * 96 * 3) as f64;
    eprintln!("4 cameras 96x96: {per_frame:.0} bytes per frame, {raw} of pixels");
    assert!(per_frame < raw * 1.05, "{per_frame} bytes per frame for {raw} bytes of pixels");
    fs::remove_dir_all(dir).unwrap();
}

/// Reads our files with the reference Python reader, which decodes CDR from the schema text.
#[test]
fn mcap_roundtrip_python_reader_agrees() {
    let importable = Command::new("python3")
        .args(["-c", "import mcap, mcap_ros2"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(importable, "python3 cannot import mcap and mcap_ros2: run `just setup`");
    let dir = temp_dir("python");
    let path = dir.join("ep.mcap");
    write_episode(&path, &episode(&["a", "b"], 8, 6, 5)).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/check_mcap.py");
    let run = |frames: &str| {
        Command::new("python3")
            .arg(&script)
            .arg(&path)
            .args(["--expect-frames", frames, "--cameras", "a,b"])
            .output()
            .unwrap()
    };
    let ok = run("5");
    let stdout = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{stdout}{}", String::from_utf8_lossy(&ok.stderr));
    assert!(stdout.contains("/camera/a: 5"), "{stdout}");
    assert!(!run("6").status.success(), "the checker must fail on a wrong frame count");
    fs::remove_dir_all(dir).unwrap();
}
