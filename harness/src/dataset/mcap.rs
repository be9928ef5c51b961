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

const SCHEMA_ENCODING: &str = "ros2msg";
const MESSAGE_ENCODING: &str = "cdr";
const IMAGE_SCHEMA: &str = "sensor_msgs/msg/Image";
const JOINT_STATE_SCHEMA: &str = "sensor_msgs/msg/JointState";
const CAMERA_PREFIX: &str = "/camera/";
const PROPRIO_TOPIC: &str = "/proprio";
const ACTION_TOPIC: &str = "/action";
const METADATA_NAME: &str = "episode";
const RGB8: &str = "rgb8";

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

/// `builtin_interfaces/Time`, kept as nanoseconds since the episode's time origin.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Stamp {
    ns: u64,
}

impl Stamp {
    fn from_seconds(t: f64) -> Result<Stamp> {
        let ns = (t * 1e9).round();
        // `sec` is an int32 on the wire.
        ensure!(
            t.is_finite() && ns >= 0.0 && ns < (i32::MAX as f64 + 1.0) * 1e9,
            "{t} s is not a time in [0, 2^31) s"
        );
        Ok(Stamp { ns: ns as u64 })
    }

    fn seconds(self) -> f64 {
        self.ns as f64 / 1e9
    }

    fn write(self, w: &mut CdrWriter) {
        w.i32((self.ns / 1_000_000_000) as i32);
        w.u32((self.ns % 1_000_000_000) as u32);
    }

    fn read(r: &mut CdrReader) -> Result<Stamp> {
        let sec = r.i32().context("header.stamp.sec")?;
        let nanosec = r.u32().context("header.stamp.nanosec")?;
        ensure!(
            sec >= 0 && nanosec < 1_000_000_000,
            "header.stamp {sec} s {nanosec} ns is not a valid time"
        );
        Ok(Stamp { ns: sec as u64 * 1_000_000_000 + u64::from(nanosec) })
    }
}

fn encode_image(stamp: Stamp, frame_id: &str, image: &Image) -> Result<Vec<u8>> {
    let (w, h) = (image.width, image.height);
    ensure!(
        image.rgb.len() == 3 * w * h,
        "{w}x{h} RGB image has {} bytes, expected {}",
        image.rgb.len(),
        3 * w * h
    );
    let step = u32::try_from(3 * w).context("image too wide")?;
    let mut c = CdrWriter::with_capacity(64 + frame_id.len() + image.rgb.len());
    stamp.write(&mut c);
    c.string(frame_id);
    c.u32(u32::try_from(h).context("image too tall")?);
    c.u32(step / 3);
    c.string(RGB8);
    c.u8(0); // is_bigendian: irrelevant for 8-bit channels.
    c.u32(step);
    c.bytes(&image.rgb);
    Ok(c.buf)
}

fn decode_image(data: &[u8]) -> Result<(Stamp, Image)> {
    let mut r = CdrReader::new(data)?;
    let stamp = Stamp::read(&mut r)?;
    r.string().context("header.frame_id")?;
    let height = r.u32().context("height")? as usize;
    let width = r.u32().context("width")? as usize;
    let encoding = r.string().context("encoding")?;
    ensure!(encoding == RGB8, "encoding {encoding:?}, expected {RGB8:?}");
    r.u8().context("is_bigendian")?;
    let step = r.u32().context("step")? as usize;
    ensure!(
        step == 3 * width,
        "step {step} for an rgb8 image {width} wide, expected {}",
        3 * width
    );
    let rgb = r.bytes().context("data")?;
    ensure!(
        rgb.len() == step * height,
        "data has {} bytes, expected {height} rows of {step}",
        rgb.len()
    );
    Ok((stamp, Image { width, height, rgb: rgb.to_vec() }))
}

fn encode_joint_state(stamp: Stamp, names: &[String], values: &[f32]) -> Vec<u8> {
    let mut c = CdrWriter::with_capacity(
        64 + names.iter().map(|n| n.len() + 8).sum::<usize>() + 8 * values.len(),
    );
    stamp.write(&mut c);
    c.string("");
    c.seq_len(names.len());
    for n in names {
        c.string(n);
    }
    c.seq_len(values.len());
    for &v in values {
        c.f64(f64::from(v));
    }
    c.seq_len(0); // velocity
    c.seq_len(0); // effort
    c.buf
}

#[derive(Debug)]
struct JointState {
    stamp: Stamp,
    names: Vec<String>,
    positions: Vec<f64>,
}

impl JointState {
    /// The positions as `f32`, after checking the joint names are the expected ones in order.
    fn positions_for(self, expected: &[String]) -> Result<Vec<f32>> {
        ensure!(self.names == expected, "joint names {:?}, metadata says {expected:?}", self.names);
        ensure!(
            self.positions.len() == self.names.len(),
            "{} positions for {} names",
            self.positions.len(),
            self.names.len()
        );
        // Written from f32, so the narrowing is exact.
        Ok(self.positions.into_iter().map(|p| p as f32).collect())
    }
}

fn decode_joint_state(data: &[u8]) -> Result<JointState> {
    let mut r = CdrReader::new(data)?;
    let stamp = Stamp::read(&mut r)?;
    r.string().context("header.frame_id")?;
    let n = r.seq_len(4).context("name")?;
    let names =
        (0..n).map(|i| r.string().with_context(|| format!("name[{i}]"))).collect::<Result<_>>()?;
    let positions = r.f64_seq().context("position")?;
    r.f64_seq().context("velocity")?;
    r.f64_seq().context("effort")?;
    Ok(JointState { stamp, names, positions })
}

/// Little-endian CDR encapsulation: the 4-byte header, then primitives aligned to their size
/// counted from the end of the header.
struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    fn with_capacity(n: usize) -> Self {
        let mut buf = Vec::with_capacity(n + 4);
        buf.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        CdrWriter { buf }
    }

    fn align(&mut self, n: usize) {
        let pad = (n - (self.buf.len() - 4) % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn seq_len(&mut self, n: usize) {
        self.u32(u32::try_from(n).expect("CDR sequences hold at most 2^32 elements"));
    }

    /// Length including the NUL terminator, then the bytes and the NUL.
    fn string(&mut self, s: &str) {
        self.seq_len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    fn bytes(&mut self, b: &[u8]) {
        self.seq_len(b.len());
        self.buf.extend_from_slice(b);
    }
}

/// Reads what [`CdrWriter`] writes; every read is bounds-checked so corrupt data is an error.
struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    fn new(data: &'a [u8]) -> Result<Self> {
        ensure!(data.len() >= 4, "{} bytes, too short for a CDR header", data.len());
        // Byte 1 is the representation: 0 big-endian CDR, 1 little-endian CDR.
        ensure!(
            data[0] == 0 && data[1] == 1,
            "CDR header {:02x?}, expected little-endian CDR (00 01)",
            &data[..4]
        );
        Ok(CdrReader { data, pos: 4 })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let left = self.data.len() - self.pos;
        ensure!(n <= left, "needs {n} bytes at offset {}, the message has {left} left", self.pos);
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn align(&mut self, n: usize) -> Result<()> {
        let pad = (n - (self.pos - 4) % n) % n;
        self.take(pad).map(drop)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.align(N)?;
        Ok(self.take(N)?.try_into().expect("take returns N bytes"))
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32> {
        self.array().map(u32::from_le_bytes)
    }

    fn i32(&mut self) -> Result<i32> {
        self.array().map(i32::from_le_bytes)
    }

    fn f64(&mut self) -> Result<f64> {
        self.array().map(f64::from_le_bytes)
    }

    /// A sequence length, checked against the bytes left so corrupt lengths cannot allocate.
    fn seq_len(&mut self, min_elem_size: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        let left = self.data.len() - self.pos;
        ensure!(
            n.saturating_mul(min_elem_size) <= left,
            "sequence of {n} elements, only {left} bytes left"
        );
        Ok(n)
    }

    fn string(&mut self) -> Result<String> {
        let n = self.seq_len(1)?;
        // Some writers encode "" as length 0 rather than a lone NUL.
        let bytes = match self.take(n)? {
            [] => &[][..],
            [s @ .., 0] => s,
            _ => bail!("string of {n} bytes is not NUL-terminated"),
        };
        Ok(std::str::from_utf8(bytes).context("string is not UTF-8")?.to_string())
    }

    fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.seq_len(1)?;
        self.take(n)
    }

    fn f64_seq(&mut self) -> Result<Vec<f64>> {
        let n = self.seq_len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }
}

#[cfg(test)]
mod tests {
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
                images: (0..cameras.len())
                    .map(|c| image(width, height, (10 * c + k) as u8))
                    .collect(),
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
        let mut w =
            WriteOptions::new().create(BufWriter::new(File::create(path).unwrap())).unwrap();
        let image = w.add_schema(IMAGE_SCHEMA, SCHEMA_ENCODING, IMAGE_DEF.as_bytes()).unwrap();
        let joints =
            w.add_schema(JOINT_STATE_SCHEMA, SCHEMA_ENCODING, JOINT_STATE_DEF.as_bytes()).unwrap();
        w.add_channel(image, "/camera/a", MESSAGE_ENCODING, &BTreeMap::new()).unwrap();
        w.add_channel(joints, PROPRIO_TOPIC, MESSAGE_ENCODING, &BTreeMap::new()).unwrap();
        if let Some(name) = action_schema {
            let schema = w.add_schema(name, SCHEMA_ENCODING, b"float64 x\n").unwrap();
            w.add_channel(schema, ACTION_TOPIC, MESSAGE_ENCODING, &BTreeMap::new()).unwrap();
        }
        w.write_metadata(&Metadata {
            name: METADATA_NAME.into(),
            metadata: meta_to_strings(&ep.meta),
        })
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
        let mut expected =
            vec![0, 1, 0, 0, 1, 0, 0, 0, 0x00, 0x65, 0xcd, 0x1d, 1, 0, 0, 0, 0, 0, 0, 0];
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
}
