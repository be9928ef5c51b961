//! The ROS 2 messages of an episode file (`sensor_msgs/msg/Image`, `sensor_msgs/msg/JointState`)
//! in little-endian CDR.

use anyhow::{Context, Result, bail, ensure};
use tasks::Image;

const RGB8: &str = "rgb8";

/// `builtin_interfaces/Time`, kept as nanoseconds since the episode's time origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Stamp {
    pub(super) ns: u64,
}

impl Stamp {
    pub(super) fn from_seconds(t: f64) -> Result<Stamp> {
        let ns = (t * 1e9).round();
        // `sec` is an int32 on the wire.
        ensure!(
            t.is_finite() && ns >= 0.0 && ns < (i32::MAX as f64 + 1.0) * 1e9,
            "{t} s is not a time in [0, 2^31) s"
        );
        Ok(Stamp { ns: ns as u64 })
    }

    pub(super) fn seconds(self) -> f64 {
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

pub(super) fn encode_image(stamp: Stamp, frame_id: &str, image: &Image) -> Result<Vec<u8>> {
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

pub(super) fn decode_image(data: &[u8]) -> Result<(Stamp, Image)> {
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

pub(super) fn encode_joint_state(stamp: Stamp, names: &[String], values: &[f32]) -> Vec<u8> {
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
pub(super) struct JointState {
    pub(super) stamp: Stamp,
    pub(super) names: Vec<String>,
    pub(super) positions: Vec<f64>,
}

impl JointState {
    /// The positions as `f32`, after checking the joint names are the expected ones in order.
    pub(super) fn positions_for(self, expected: &[String]) -> Result<Vec<f32>> {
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

pub(super) fn decode_joint_state(data: &[u8]) -> Result<JointState> {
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
