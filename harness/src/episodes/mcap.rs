//! One MCAP file per episode, as ROS 2 messages (`ros2msg` schemas, CDR) so that Foxglove, the
//! `mcap` CLI and `mcap-ros2-support` read it without our code:
//!
//! - `/camera/<name>`: `sensor_msgs/msg/Image`, "rgb8", one per frame;
//! - `/proprio`, `/action`: `sensor_msgs/msg/JointState` (names and positions only);
//! - Metadata record "episode": every `EpisodeMeta` field as a string, lists as JSON arrays.
//!
//! Log time, publish time and header stamps are the frame time in nanoseconds, so times come
//! back rounded to the nanosecond.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::{BufWriter, Read};
use std::path::Path;
use std::str::FromStr;

use ::mcap::WriteOptions;
use ::mcap::records::{MessageHeader, Metadata, Record};
use ::mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use anyhow::{Context, Result, anyhow, bail, ensure};
use tasks::{EpisodeMeta, EpisodeRecord, Frame, Image};

use super::ros2::{
    JointState, Stamp, decode_image, decode_joint_state, encode_image, encode_joint_state,
};

const SCHEMA_ENCODING: &str = "ros2msg";
const MESSAGE_ENCODING: &str = "cdr";
const IMAGE_SCHEMA: &str = "sensor_msgs/msg/Image";
const JOINT_STATE_SCHEMA: &str = "sensor_msgs/msg/JointState";
const CAMERA_PREFIX: &str = "/camera/";
const PROPRIO_TOPIC: &str = "/proprio";
const ACTION_TOPIC: &str = "/action";
const METADATA_NAME: &str = "episode";

/// The nested definitions every ROS 2 message with a header carries, in `ros2 bag`'s layout.
macro_rules! with_header_defs {
    ($main:literal) => {
        concat!(
            $main,
            "================================================================================\n",
            "MSG: std_msgs/Header\n",
            "builtin_interfaces/Time stamp\n",
            "string frame_id\n",
            "================================================================================\n",
            "MSG: builtin_interfaces/Time\n",
            "int32 sec\n",
            "uint32 nanosec\n",
        )
    };
}

const IMAGE_DEF: &str = with_header_defs!(
    "std_msgs/Header header\n\
     uint32 height\n\
     uint32 width\n\
     string encoding\n\
     uint8 is_bigendian\n\
     uint32 step\n\
     uint8[] data\n"
);

const JOINT_STATE_DEF: &str = with_header_defs!(
    "std_msgs/Header header\n\
     string[] name\n\
     float64[] position\n\
     float64[] velocity\n\
     float64[] effort\n"
);

/// Writes `episode` to `path` via a temporary file in the same directory, so a failed or
/// interrupted write never leaves a partial file under the final name.
pub fn write_episode(path: &Path, episode: &EpisodeRecord) -> Result<()> {
    let name = path
        .file_name()
        .ok_or_else(|| anyhow!("episode path {} has no file name", path.display()))?;
    let tmp =
        path.with_file_name(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
    let written = write_to(&tmp, episode).and_then(|()| {
        fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    });
    if written.is_err() {
        // The temporary file is garbage whatever went wrong; the first error is the one to report.
        let _ = fs::remove_file(&tmp);
    }
    written.with_context(|| format!("writing episode {}", path.display()))
}

fn write_to(tmp: &Path, episode: &EpisodeRecord) -> Result<()> {
    let meta = &episode.meta;
    let file = File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut w = WriteOptions::new().profile("ros2").create(BufWriter::new(file))?;

    let image_schema = w.add_schema(IMAGE_SCHEMA, SCHEMA_ENCODING, IMAGE_DEF.as_bytes())?;
    let joint_schema =
        w.add_schema(JOINT_STATE_SCHEMA, SCHEMA_ENCODING, JOINT_STATE_DEF.as_bytes())?;
    let no_metadata = BTreeMap::new();
    let cameras = meta
        .cameras
        .iter()
        .map(|c| {
            w.add_channel(
                image_schema,
                &format!("{CAMERA_PREFIX}{c}"),
                MESSAGE_ENCODING,
                &no_metadata,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let proprio = w.add_channel(joint_schema, PROPRIO_TOPIC, MESSAGE_ENCODING, &no_metadata)?;
    let action = w.add_channel(joint_schema, ACTION_TOPIC, MESSAGE_ENCODING, &no_metadata)?;
    // Metadata first, so a streaming reader knows the names before the first message.
    w.write_metadata(&Metadata { name: METADATA_NAME.into(), metadata: meta_to_strings(meta) })?;

    for (i, frame) in episode.frames.iter().enumerate() {
        let stamp = Stamp::from_seconds(frame.time).with_context(|| format!("frame {i}: time"))?;
        let sequence = u32::try_from(i).context("more than 2^32 frames")?;
        let header = |channel_id| MessageHeader {
            channel_id,
            sequence,
            log_time: stamp.ns,
            publish_time: stamp.ns,
        };
        ensure!(
            frame.images.len() == meta.cameras.len(),
            "frame {i}: {} images for {} cameras {:?}",
            frame.images.len(),
            meta.cameras.len(),
            meta.cameras
        );
        for ((camera, &channel), image) in meta.cameras.iter().zip(&cameras).zip(&frame.images) {
            let data = encode_image(stamp, camera, image)
                .with_context(|| format!("frame {i}: camera {camera:?}"))?;
            w.write_to_known_channel(&header(channel), &data)?;
        }
        let joints = [
            (proprio, "proprio", &meta.proprio_names, &frame.proprio),
            (action, "action", &meta.action_names, &frame.action),
        ];
        for (channel, field, names, values) in joints {
            ensure!(
                values.len() == names.len(),
                "frame {i}: {} {field} values for {} {field}_names",
                values.len(),
                names.len()
            );
            w.write_to_known_channel(&header(channel), &encode_joint_state(stamp, names, values))?;
        }
    }

    w.finish()?;
    let file = w
        .into_inner()
        .into_inner()
        .map_err(|e| e.into_error())
        .with_context(|| format!("flushing {}", tmp.display()))?;
    // Durable before the rename makes it visible under its real name.
    file.sync_all().with_context(|| format!("syncing {}", tmp.display()))
}

/// Reads an episode written by [`write_episode`], checking every channel, schema and message.
pub fn read_episode(path: &Path) -> Result<EpisodeRecord> {
    read_from(path).with_context(|| format!("reading episode {}", path.display()))
}

/// What a channel carries, decided from its topic when its Channel record is read.
enum Topic {
    Camera(String),
    Proprio,
    Action,
    /// Someone else's channel (e.g. added by a tool): skipped.
    Other,
}

/// Messages by channel; a channel is present as soon as its Channel record is, messages or not.
#[derive(Default)]
struct Decoded {
    meta: Option<EpisodeMeta>,
    cameras: HashMap<String, Vec<(Stamp, Image)>>,
    proprio: Option<Vec<JointState>>,
    action: Option<Vec<JointState>>,
}

fn read_from(path: &Path) -> Result<EpisodeRecord> {
    let mut file = File::open(path)?;
    let len = file.metadata()?.len();
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            // Before yielding any record of a chunk: mcap 0.26 panics on some corrupt chunk
            // contents (an inner record longer than its chunk) instead of returning an error.
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            // A corrupt record length must fail, not allocate whatever it says.
            .with_record_length_limit(usize::try_from(len).unwrap_or(usize::MAX)),
    );
    // (schema name, encoding) by schema id, and what each channel id carries.
    let mut schemas: HashMap<u16, (String, String)> = HashMap::new();
    let mut channels: HashMap<u16, (String, Topic)> = HashMap::new();
    let mut out = Decoded::default();
    while let Some(event) = reader.next_event() {
        match event.context("not a readable MCAP file")? {
            LinearReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need))?;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => match ::mcap::parse_record(opcode, data)
                .with_context(|| format!("malformed record (opcode {opcode:#04x})"))?
            {
                Record::Schema { header, .. } => {
                    schemas.insert(header.id, (header.name, header.encoding));
                }
                Record::Channel(ch) => {
                    if let Some((topic, _)) = channels.get(&ch.id) {
                        // The summary section repeats every channel; a different topic is corruption.
                        ensure!(
                            *topic == ch.topic,
                            "channel id {} is both {topic:?} and {:?}",
                            ch.id,
                            ch.topic
                        );
                        continue;
                    }
                    let topic = classify(&ch, &schemas)?;
                    match &topic {
                        Topic::Camera(camera) => {
                            ensure!(
                                out.cameras.insert(camera.clone(), vec![]).is_none(),
                                "two channels {}",
                                ch.topic
                            )
                        }
                        Topic::Proprio => {
                            ensure!(
                                out.proprio.replace(vec![]).is_none(),
                                "two channels {PROPRIO_TOPIC}"
                            )
                        }
                        Topic::Action => ensure!(
                            out.action.replace(vec![]).is_none(),
                            "two channels {ACTION_TOPIC}"
                        ),
                        Topic::Other => {}
                    }
                    channels.insert(ch.id, (ch.topic, topic));
                }
                Record::Message { header, data } => {
                    let (name, topic) = channels.get(&header.channel_id).ok_or_else(|| {
                        anyhow!("message on unknown channel id {}", header.channel_id)
                    })?;
                    let at = || format!("message {} on {name}", header.sequence);
                    match topic {
                        Topic::Camera(camera) => {
                            let image = decode_image(&data).with_context(at)?;
                            out.cameras.entry(camera.clone()).or_default().push(image);
                        }
                        Topic::Proprio => out
                            .proprio
                            .get_or_insert_default()
                            .push(decode_joint_state(&data).with_context(at)?),
                        Topic::Action => out
                            .action
                            .get_or_insert_default()
                            .push(decode_joint_state(&data).with_context(at)?),
                        Topic::Other => {}
                    }
                }
                Record::Metadata(m) if m.name == METADATA_NAME => {
                    ensure!(out.meta.is_none(), "two {METADATA_NAME:?} metadata records");
                    out.meta = Some(
                        meta_from_strings(&m.metadata)
                            .with_context(|| format!("metadata {METADATA_NAME:?}"))?,
                    );
                }
                _ => {}
            },
        }
    }
    assemble(out)
}

/// Checks a channel's encodings and schema against its topic.
fn classify(
    ch: &::mcap::records::Channel,
    schemas: &HashMap<u16, (String, String)>,
) -> Result<Topic> {
    let (topic, expected) = if let Some(camera) = ch.topic.strip_prefix(CAMERA_PREFIX) {
        (Topic::Camera(camera.to_string()), IMAGE_SCHEMA)
    } else if ch.topic == PROPRIO_TOPIC {
        (Topic::Proprio, JOINT_STATE_SCHEMA)
    } else if ch.topic == ACTION_TOPIC {
        (Topic::Action, JOINT_STATE_SCHEMA)
    } else {
        return Ok(Topic::Other);
    };
    let (name, encoding) = schemas
        .get(&ch.schema_id)
        .ok_or_else(|| anyhow!("channel {} has no schema (id {})", ch.topic, ch.schema_id))?;
    ensure!(
        name == expected && encoding == SCHEMA_ENCODING,
        "channel {} has schema {name:?} ({encoding}), expected {expected:?} ({SCHEMA_ENCODING})",
        ch.topic
    );
    ensure!(
        ch.message_encoding == MESSAGE_ENCODING,
        "channel {} has message encoding {:?}, expected {MESSAGE_ENCODING:?}",
        ch.topic,
        ch.message_encoding
    );
    Ok(topic)
}

/// Joins the channels into frames, checking counts, stamps and names against the metadata.
fn assemble(mut d: Decoded) -> Result<EpisodeRecord> {
    let meta = d.meta.ok_or_else(|| anyhow!("no {METADATA_NAME:?} metadata record"))?;
    if let Some(extra) = d.cameras.keys().find(|c| !meta.cameras.contains(c)) {
        bail!(
            "channel {CAMERA_PREFIX}{extra} is not among the metadata's cameras {:?}",
            meta.cameras
        );
    }
    let proprio = d.proprio.ok_or_else(|| anyhow!("missing channel {PROPRIO_TOPIC}"))?;
    let action = d.action.ok_or_else(|| anyhow!("missing channel {ACTION_TOPIC}"))?;
    let n = proprio.len();
    let mut cameras = Vec::with_capacity(meta.cameras.len());
    for camera in &meta.cameras {
        let images = d
            .cameras
            .remove(camera)
            .ok_or_else(|| anyhow!("missing channel {CAMERA_PREFIX}{camera}"))?;
        ensure!(
            images.len() == n,
            "{CAMERA_PREFIX}{camera} has {} messages but {PROPRIO_TOPIC} has {n}",
            images.len()
        );
        cameras.push(images.into_iter());
    }
    ensure!(
        action.len() == n,
        "{ACTION_TOPIC} has {} messages but {PROPRIO_TOPIC} has {n}",
        action.len()
    );

    let mut frames = Vec::with_capacity(n);
    for (i, (proprio, action)) in proprio.into_iter().zip(action).enumerate() {
        let stamp = proprio.stamp;
        let mut images = Vec::with_capacity(cameras.len());
        for (camera, iter) in meta.cameras.iter().zip(&mut cameras) {
            let (s, image) = iter.next().expect("counts checked above");
            ensure!(
                s == stamp,
                "frame {i}: {CAMERA_PREFIX}{camera} stamp {} ns, {PROPRIO_TOPIC} {} ns",
                s.ns,
                stamp.ns
            );
            images.push(image);
        }
        ensure!(
            action.stamp == stamp,
            "frame {i}: {ACTION_TOPIC} stamp {} ns, {PROPRIO_TOPIC} {} ns",
            action.stamp.ns,
            stamp.ns
        );
        let proprio = proprio
            .positions_for(&meta.proprio_names)
            .with_context(|| format!("frame {i}: {PROPRIO_TOPIC}"))?;
        let action = action
            .positions_for(&meta.action_names)
            .with_context(|| format!("frame {i}: {ACTION_TOPIC}"))?;
        frames.push(Frame { time: stamp.seconds(), images, proprio, action });
    }
    Ok(EpisodeRecord { meta, frames })
}

fn meta_to_strings(m: &EpisodeMeta) -> BTreeMap<String, String> {
    let list =
        |v: &[String]| serde_json::to_string(v).expect("a list of strings always serializes");
    [
        ("task", m.task.clone()),
        ("variant", m.variant.clone()),
        ("seed", m.seed.to_string()),
        ("embodiment", m.embodiment.clone()),
        ("prompt", m.prompt.clone()),
        // Rust's shortest round-trip formatting: parses back to the same f64.
        ("control_hz", m.control_hz.to_string()),
        ("action_mode", m.action_mode.clone()),
        ("cameras", list(&m.cameras)),
        ("proprio_names", list(&m.proprio_names)),
        ("action_names", list(&m.action_names)),
        ("success", m.success.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

fn meta_from_strings(m: &BTreeMap<String, String>) -> Result<EpisodeMeta> {
    let text = |k: &str| field(m, k).cloned();
    let list = |k: &str| -> Result<Vec<String>> {
        serde_json::from_str(field(m, k)?)
            .with_context(|| format!("field {k:?} is not a JSON list of strings"))
    };
    Ok(EpisodeMeta {
        task: text("task")?,
        variant: text("variant")?,
        seed: parsed(m, "seed")?,
        embodiment: text("embodiment")?,
        prompt: text("prompt")?,
        control_hz: parsed(m, "control_hz")?,
        action_mode: text("action_mode")?,
        cameras: list("cameras")?,
        proprio_names: list("proprio_names")?,
        action_names: list("action_names")?,
        success: parsed(m, "success")?,
    })
}

fn field<'a>(m: &'a BTreeMap<String, String>, k: &str) -> Result<&'a String> {
    m.get(k).ok_or_else(|| anyhow!("missing field {k:?}"))
}

fn parsed<T: FromStr>(m: &BTreeMap<String, String>, k: &str) -> Result<T>
where
    T::Err: std::error::Error + Send + Sync + 'static,
{
    let s = field(m, k)?;
    s.parse().with_context(|| format!("field {k:?} = {s:?}"))
}

#[cfg(test)]
mod tests;
