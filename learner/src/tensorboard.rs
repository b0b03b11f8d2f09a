//! TensorBoard event files, so that a run can be watched live with `tensorboard --logdir
//! runs/` like Stable-Baselines3, CleanRL or Sample Factory runs.
//!
//! The documented format, written directly (a few fields, no protobuf dependency): a file
//! `events.out.tfevents.<seconds>.<host>` of TFRecord records, each
//! `[length u64][masked CRC-32C of length u32][data][masked CRC-32C of data u32]`, little
//! endian, whose data is a serialised `tensorflow.Event`: the first one carries
//! `file_version = "brain.Event:2"`, the others a `Summary` of scalar `Value`s (tag,
//! simple_value) at a step. The reader below reads them back (for tests and tools).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// The CRC TFRecord uses: CRC-32C, rotated and offset ("masked").
fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    (crc.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited protobuf field.
fn bytes_field(field: u64, data: &[u8], out: &mut Vec<u8>) {
    varint(field << 3 | 2, out);
    varint(data.len() as u64, out);
    out.extend_from_slice(data);
}

/// An `Event` with wall time, step and either a file version or one scalar.
fn event(wall_time: f64, step: i64, body: EventBody) -> Vec<u8> {
    let mut e = Vec::new();
    varint(1 << 3 | 1, &mut e);
    e.extend_from_slice(&wall_time.to_le_bytes());
    varint(2 << 3, &mut e);
    varint(step as u64, &mut e);
    match body {
        EventBody::FileVersion(v) => bytes_field(3, v.as_bytes(), &mut e),
        EventBody::Scalar(tag, value) => {
            let mut val = Vec::new();
            bytes_field(1, tag.as_bytes(), &mut val);
            varint(2 << 3 | 5, &mut val);
            val.extend_from_slice(&value.to_le_bytes());
            let mut summary = Vec::new();
            bytes_field(1, &val, &mut summary);
            bytes_field(5, &summary, &mut e);
        }
    }
    e
}

enum EventBody<'a> {
    FileVersion(&'a str),
    Scalar(&'a str, f32),
}

/// Appends scalars to one event file.
pub struct EventWriter {
    file: std::io::BufWriter<std::fs::File>,
    pub path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

impl EventWriter {
    /// A new event file in `dir` (created if needed). Each learner start opens its own, as
    /// TensorBoard expects: it reads every file of the folder.
    pub fn create(dir: &Path) -> Result<EventWriter> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let host = std::fs::read_to_string("/etc/hostname").unwrap_or_else(|_| "localhost".into());
        let name = format!("events.out.tfevents.{}.{}.{}", now() as u64, host.trim(), std::process::id());
        let path = dir.join(name);
        let file = std::fs::File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = EventWriter { file: std::io::BufWriter::new(file), path };
        w.record(&event(now(), 0, EventBody::FileVersion("brain.Event:2")))?;
        Ok(w)
    }

    fn record(&mut self, data: &[u8]) -> Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.file.write_all(&len)?;
        self.file.write_all(&masked_crc(&len).to_le_bytes())?;
        self.file.write_all(data)?;
        self.file.write_all(&masked_crc(data).to_le_bytes())?;
        Ok(())
    }

    /// One scalar; non-finite values are skipped (TensorBoard cannot plot them).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<()> {
        if !value.is_finite() {
            return Ok(());
        }
        self.record(&event(now(), step as i64, EventBody::Scalar(tag, value as f32)))
    }

    /// Every number of a JSON object as a scalar, tags joined with '/' (arrays by index).
    pub fn json(&mut self, prefix: &str, step: u64, v: &serde_json::Value) -> Result<()> {
        match v {
            serde_json::Value::Number(n) => self.scalar(prefix, step, n.as_f64().unwrap_or(f64::NAN)),
            serde_json::Value::Object(m) => {
                for (k, x) in m {
                    let tag = if prefix.is_empty() { k.clone() } else { format!("{prefix}/{k}") };
                    self.json(&tag, step, x)?;
                }
                Ok(())
            }
            serde_json::Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    self.json(&format!("{prefix}/{i}"), step, x)?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Make what was written visible to a reader now.
    pub fn flush(&mut self) -> Result<()> {
        self.file.flush()?;
        Ok(())
    }
}

/// One scalar read back: (tag, step, value).
pub type ScalarEvent = (String, i64, f32);

fn read_varint(b: &[u8], i: &mut usize) -> Result<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*i).context("truncated varint")?;
        *i += 1;
        v |= ((byte & 0x7f) as u64) << shift;
        if byte < 0x80 {
            return Ok(v);
        }
    }
    bail!("varint too long")
}

/// A protobuf field: (field number, wire type, bytes of a fixed or length-delimited value,
/// the value of a varint).
type Field = (u64, u64, Vec<u8>, u64);

/// The fields of a protobuf message.
fn fields(b: &[u8]) -> Result<Vec<Field>> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let key = read_varint(b, &mut i)?;
        let (field, wire) = (key >> 3, key & 7);
        match wire {
            0 => {
                let v = read_varint(b, &mut i)?;
                out.push((field, wire, Vec::new(), v));
            }
            1 | 5 => {
                let n = if wire == 1 { 8 } else { 4 };
                let data = b.get(i..i + n).context("truncated fixed field")?.to_vec();
                i += n;
                out.push((field, wire, data, 0));
            }
            2 => {
                let n = read_varint(b, &mut i)? as usize;
                let data = b.get(i..i + n).context("truncated field")?.to_vec();
                i += n;
                out.push((field, wire, data, 0));
            }
            w => bail!("unexpected wire type {w}"),
        }
    }
    Ok(out)
}

/// Read every scalar of an event file, checking each record's CRCs; also returns whether
/// the first event names the file version.
pub fn read_scalars(path: &Path) -> Result<(bool, Vec<ScalarEvent>)> {
    let b = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut i = 0;
    let mut out = Vec::new();
    let mut versioned = false;
    let mut first = true;
    while i < b.len() {
        let len_bytes = b.get(i..i + 8).context("truncated record length")?;
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let crc = u32::from_le_bytes(b.get(i + 8..i + 12).context("truncated record")?.try_into().expect("4"));
        if crc != masked_crc(len_bytes) {
            bail!("{}: bad length CRC at byte {i}", path.display());
        }
        let data = b.get(i + 12..i + 12 + len).context("truncated record data")?;
        let crc =
            u32::from_le_bytes(b.get(i + 12 + len..i + 16 + len).context("truncated record")?.try_into().expect("4"));
        if crc != masked_crc(data) {
            bail!("{}: bad data CRC at byte {i}", path.display());
        }
        i += 16 + len;
        let mut step = 0i64;
        for (field, _, bytes, v) in fields(data)? {
            match field {
                2 => step = v as i64,
                3 if first => versioned = String::from_utf8_lossy(&bytes).starts_with("brain.Event:"),
                5 => {
                    for (_, _, value, _) in fields(&bytes)?.into_iter().filter(|f| f.0 == 1) {
                        let (mut tag, mut x) = (String::new(), f32::NAN);
                        for (k, _, d, _) in fields(&value)? {
                            match k {
                                1 => tag = String::from_utf8_lossy(&d).to_string(),
                                2 => x = f32::from_le_bytes(d.as_slice().try_into().context("simple_value")?),
                                _ => {}
                            }
                        }
                        out.push((tag, step, x));
                    }
                }
                _ => {}
            }
        }
        first = false;
    }
    Ok((versioned, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_written_read_back_with_their_steps_and_checksums() {
        // The catalogued CRC-32C check value, and TFRecord's masking of it.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        let dir = std::env::temp_dir().join(format!("adrl-tb-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = EventWriter::create(&dir).unwrap();
        w.scalar("return", 10, 1.5).unwrap();
        w.scalar("nan is skipped", 11, f64::NAN).unwrap();
        w.json("train", 20, &serde_json::json!({"losses": {"critic": 0.25}, "eps": [0.1, 0.2], "name": "x"})).unwrap();
        w.flush().unwrap();
        let (versioned, s) = read_scalars(&w.path).unwrap();
        assert!(versioned);
        assert_eq!(
            s,
            vec![
                ("return".to_string(), 10, 1.5),
                ("train/eps/0".to_string(), 20, 0.1),
                ("train/eps/1".to_string(), 20, 0.2),
                ("train/losses/critic".to_string(), 20, 0.25),
            ]
        );
        // A flipped byte is caught.
        let mut bytes = std::fs::read(&w.path).unwrap();
        let last = bytes.len() - 6;
        bytes[last] ^= 1;
        std::fs::write(&w.path, bytes).unwrap();
        assert!(read_scalars(&w.path).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
