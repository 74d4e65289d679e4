//! The MCAP side of the logger: one file at a time, rotated by size or age, with every chunk
//! closed and flushed to the file at least every `chunk_interval`, so a killed logger loses at most
//! that much.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use anyhow::Context;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};

use crate::record::{BusMsg, Channel, MESSAGE_ENCODING, SCHEMA_ENCODING};

/// When to start a new file and how often to close a chunk.
#[derive(Debug, Clone, Copy)]
pub struct Rotation {
    /// Start a new file once the current one has reached this many bytes on disk.
    pub max_bytes: u64,
    /// Start a new file once the current one is this old.
    pub max_age: Duration,
    /// Close the current chunk (and flush it to the file) at least this often.
    pub chunk_interval: Duration,
}

struct Open {
    w: Writer<BufWriter<File>>,
    path: PathBuf,
    ids: [u16; Channel::ALL.len()],
    seq: [u32; Channel::ALL.len()],
    opened: Instant,
    last_flush: Instant,
    unflushed: bool,
}

/// Writes bus messages to `DIR/osl-<prefix>-<UTC start time>-<NNN>.mcap`.
pub struct RotatingWriter {
    dir: PathBuf,
    prefix: String,
    started: String,
    rotation: Rotation,
    open: Option<Open>,
    files: Vec<PathBuf>,
    buf: Vec<u8>,
}

fn utc_stamp(t: SystemTime) -> String {
    // 2026-01-02T03:04:05Z -> 20260102T030405Z: sorts by time, no ':' in file names.
    humantime::format_rfc3339_seconds(t)
        .to_string()
        .replace(['-', ':'], "")
}

/// CLOCK_REALTIME now, ns since the Unix epoch (MCAP log times, so tools show wall-clock time).
pub fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl RotatingWriter {
    /// A writer into `dir` (created if missing); the first file is opened on the first message.
    pub fn new(dir: &Path, prefix: &str, rotation: Rotation) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the log directory {}", dir.display()))?;
        // Absolute, so the file names in reports and the run summary work from any directory.
        let dir = std::path::absolute(dir)
            .with_context(|| format!("resolving the log directory {}", dir.display()))?;
        Ok(RotatingWriter {
            dir,
            prefix: prefix.to_string(),
            started: utc_stamp(SystemTime::now()),
            rotation,
            open: None,
            files: Vec::new(),
            buf: Vec::with_capacity(4096),
        })
    }

    /// Every file written so far, in order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    fn open_next(&mut self) -> anyhow::Result<()> {
        let path = self.dir.join(format!(
            "osl-{}-{}-{:03}.mcap",
            self.prefix,
            self.started,
            self.files.len()
        ));
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let opts = WriteOptions::new()
            .profile("osl-rt")
            .compression(Some(Compression::Zstd))
            // One thread: the writer thread itself; zstd workers would compete with the stack.
            .compression_threads(0);
        let mut w = opts
            .create(BufWriter::with_capacity(1 << 20, file))
            .with_context(|| format!("writing the MCAP header of {}", path.display()))?;
        let mut ids = [0u16; Channel::ALL.len()];
        for c in Channel::ALL {
            let schema = w.add_schema(c.schema_name(), SCHEMA_ENCODING, c.schema().as_bytes())?;
            ids[c as usize] =
                w.add_channel(schema, c.topic(), MESSAGE_ENCODING, &BTreeMap::new())?;
        }
        let mut meta = BTreeMap::new();
        meta.insert("prefix".to_string(), self.prefix.clone());
        meta.insert("file_index".to_string(), self.files.len().to_string());
        // Lets a reader map the senders' CLOCK_MONOTONIC stamps (publish_time) to wall time.
        meta.insert("wall_ns".to_string(), wall_ns().to_string());
        meta.insert("mono_ns".to_string(), osl_rt::now_ns().to_string());
        w.write_metadata(&Metadata {
            name: "osl-rt".to_string(),
            metadata: meta,
        })?;
        w.flush()?;
        tracing::info!(file = %path.display(), "logging to");
        self.files.push(path.clone());
        let now = Instant::now();
        self.open = Some(Open {
            w,
            path,
            ids,
            seq: [0; Channel::ALL.len()],
            opened: now,
            last_flush: now,
            unflushed: false,
        });
        Ok(())
    }

    /// Appends one message received at `log_time_ns` (wall clock).
    pub fn write(&mut self, msg: &BusMsg, log_time_ns: u64) -> anyhow::Result<()> {
        if self.open.is_none() {
            self.open_next()?;
        }
        msg.to_json(&mut self.buf);
        let o = self.open.as_mut().expect("opened above");
        let c = msg.channel() as usize;
        o.seq[c] = o.seq[c].wrapping_add(1);
        o.w.write_to_known_channel(
            &MessageHeader {
                channel_id: o.ids[c],
                sequence: o.seq[c],
                log_time: log_time_ns,
                publish_time: msg.t_mono_ns(),
            },
            &self.buf,
        )
        .with_context(|| format!("writing to {}", o.path.display()))?;
        o.unflushed = true;
        Ok(())
    }

    /// Closes the chunk if it is older than the chunk interval, and rotates when due. Call often.
    pub fn tick(&mut self) -> anyhow::Result<()> {
        let Some(o) = self.open.as_mut() else {
            return Ok(());
        };
        if o.unflushed && o.last_flush.elapsed() >= self.rotation.chunk_interval {
            o.w.flush()
                .with_context(|| format!("flushing {}", o.path.display()))?;
            o.last_flush = Instant::now();
            o.unflushed = false;
            let size = std::fs::metadata(&o.path).map(|m| m.len()).unwrap_or(0);
            if size >= self.rotation.max_bytes || o.opened.elapsed() >= self.rotation.max_age {
                self.close()?;
            }
        }
        Ok(())
    }

    /// Finishes the current file (summary, footer, end magic) and syncs it to disk.
    pub fn close(&mut self) -> anyhow::Result<()> {
        if let Some(mut o) = self.open.take() {
            o.w.finish()
                .with_context(|| format!("finishing {}", o.path.display()))?;
            let file =
                o.w.into_inner()
                    .into_inner()
                    .map_err(|e| anyhow::anyhow!("flushing {}: {}", o.path.display(), e.error()))?;
            file.sync_all()
                .with_context(|| format!("syncing {}", o.path.display()))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reader::{Completeness, read_log};
    use osl_msgs::{CycleTrace, SensorFrame};

    /// Size rotation (what `--rotate-mib` sets): once a file reaches `max_bytes` the next message
    /// goes to a new file, each file is complete with its own schemas, and the messages of all
    /// files together are every message written, in order, none twice.
    #[test]
    fn size_rotation_starts_a_new_file_without_losing_a_message() {
        let dir = tempfile::tempdir().expect("temp dir");
        let rotation = Rotation {
            max_bytes: 16 << 10,
            // Never by age; every tick closes the chunk, so the size is checked after each message.
            max_age: Duration::from_secs(3600),
            chunk_interval: Duration::ZERO,
        };
        let mut w = RotatingWriter::new(dir.path(), "rot", rotation).expect("writer");
        const N: u64 = 600;
        for seq in 0..N {
            let mut f = SensorFrame {
                seq,
                t_mono_ns: 1_000 + seq,
                ..Default::default()
            };
            // Values that change every message, so zstd cannot shrink the file to nothing.
            for (i, c) in f.channels.iter_mut().enumerate() {
                *c = (seq as f32 * 0.37 + i as f32).sin();
            }
            w.write(&BusMsg::Frame(f), seq).expect("write frame");
            let t = CycleTrace {
                seq,
                ..Default::default()
            };
            w.write(&BusMsg::Trace(t), seq).expect("write trace");
            w.tick().expect("tick");
        }
        w.close().expect("close");
        let files = w.files().to_vec();
        assert!(files.len() >= 3, "16 KiB per file: {files:?}");
        let mut frames = Vec::new();
        let mut traces = Vec::new();
        for (i, f) in files.iter().enumerate() {
            assert!(f.starts_with(dir.path()), "{}", f.display());
            assert!(f.to_string_lossy().ends_with(&format!("-{i:03}.mcap")));
            let len = std::fs::metadata(f).expect("file").len();
            let log = read_log(f, Completeness::Complete).expect("each file is complete");
            assert!(!log.frames.is_empty(), "{} is empty", f.display());
            assert_eq!(log.schemas.len(), Channel::ALL.len(), "{}", f.display());
            // Rotation happens at the first chunk boundary past the limit, so every file but the
            // last has reached it.
            if i + 1 < files.len() {
                assert!(len >= rotation.max_bytes, "{}: {len} bytes", f.display());
            }
            frames.extend(log.frames.iter().map(|m| m.msg.seq));
            traces.extend(log.traces.iter().map(|m| m.msg.seq));
        }
        let want: Vec<u64> = (0..N).collect();
        assert_eq!(frames, want, "every frame once, in order, across the files");
        assert_eq!(traces, want, "every trace once, in order, across the files");
    }
}
