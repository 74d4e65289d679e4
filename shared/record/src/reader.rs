//! Reads an osl-rt MCAP log back: what replay, the converter and the tests use.
//!
//! The top-level record framing (opcode, length) is walked here so that every error names the byte
//! offset of the record it is in; the records themselves are parsed and chunks decompressed (and
//! CRC-checked) by the `mcap` crate.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::read::{ChunkReader, parse_record};
use mcap::records::Record;
use osl_msgs::{
    ActuatorCommand, CycleTrace, FaultCommand, JudgeCard, OperatorMode, SensorFrame, ServiceStatus,
    SupervisorState,
};

use crate::record::{
    Channel, CommandRec, EstimateRec, FaultRec, FrameRec, JudgeRec, MESSAGE_ENCODING,
    OperatorModeRec, StatusRec, SupervisorRec, TraceRec,
};

/// A log that cannot be read: the file, the byte offset of the record concerned, and what is wrong.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{}: at byte offset {offset}: {what}", file.display())]
pub struct ReadError {
    /// The file.
    pub file: PathBuf,
    /// Offset of the top-level record (or of the end of the file) where reading stopped.
    pub offset: u64,
    /// What is wrong.
    pub what: String,
}

/// How strict to be about the end of the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completeness {
    /// The file must be complete (footer and end magic): anything else is an error.
    Complete,
    /// Stop at the first record that is cut off or damaged and keep every complete chunk before
    /// it (a logger killed mid-run leaves such a file).
    UpToDamage,
}

/// One decoded message with its MCAP times.
#[derive(Debug, Clone, PartialEq)]
pub struct Logged<T> {
    /// Receive time at the logger, wall-clock ns.
    pub log_time: u64,
    /// Sender's CLOCK_MONOTONIC stamp.
    pub publish_time: u64,
    /// The message.
    pub msg: T,
}

/// Everything in one log file.
#[derive(Debug, Default, Clone)]
pub struct Log {
    /// Sensor frames, in file order.
    pub frames: Vec<Logged<SensorFrame>>,
    /// Actuator commands.
    pub commands: Vec<Logged<ActuatorCommand>>,
    /// Actuator commands of the second inference channel (a hot standby's).
    pub commands_b: Vec<Logged<ActuatorCommand>>,
    /// Estimates (as logged; the horizon is kept as written).
    pub estimates: Vec<Logged<EstimateRec>>,
    /// Service status messages.
    pub statuses: Vec<Logged<ServiceStatus>>,
    /// Supervisor states.
    pub supervisor: Vec<Logged<SupervisorState>>,
    /// hwio's cycle traces (absent from recordings of loggers before they were recorded).
    pub traces: Vec<Logged<CycleTrace>>,
    /// Fault-injection requests.
    pub faults: Vec<Logged<FaultCommand>>,
    /// The simulator's gait scorecards (simulated runs only).
    pub judge: Vec<Logged<JudgeCard>>,
    /// The experimenter's mode choices (`osl-mode`), in file order.
    pub operator_modes: Vec<Logged<OperatorMode>>,
    /// Schema of each topic: (schema name, schema encoding, schema text).
    pub schemas: BTreeMap<String, (String, String, String)>,
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// Set when reading stopped early ([`Completeness::UpToDamage`]): where and why.
    pub damage: Option<ReadError>,
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_CHUNK: u8 = 0x06;
const OP_FOOTER: u8 = 0x02;

struct Ctx<'a> {
    file: &'a Path,
    channels: BTreeMap<u16, (Channel, String)>,
    schemas: BTreeMap<u16, (String, String, String)>,
}

impl Ctx<'_> {
    fn err(&self, offset: u64, what: impl Into<String>) -> ReadError {
        ReadError {
            file: self.file.to_path_buf(),
            offset,
            what: what.into(),
        }
    }

    /// Applies one record to `log`; `at` describes where it is for error messages.
    fn apply(
        &mut self,
        rec: Record<'_>,
        offset: u64,
        at: &str,
        log: &mut Log,
    ) -> Result<(), ReadError> {
        match rec {
            Record::Schema { header, data } => {
                let text = String::from_utf8_lossy(&data).into_owned();
                self.schemas
                    .insert(header.id, (header.name, header.encoding, text));
            }
            Record::Channel(c) => {
                let Some(ch) = Channel::of_topic(&c.topic) else {
                    // Channels of other writers are tolerated and skipped.
                    return Ok(());
                };
                if c.message_encoding != MESSAGE_ENCODING {
                    return Err(self.err(
                        offset,
                        format!(
                            "{at}: channel {:?} has message encoding {:?}, expected {MESSAGE_ENCODING:?}",
                            c.topic, c.message_encoding
                        ),
                    ));
                }
                if let Some(s) = self.schemas.get(&c.schema_id) {
                    log.schemas.insert(c.topic.clone(), s.clone());
                }
                self.channels.insert(c.id, (ch, c.topic));
            }
            Record::Message { header, data } => {
                let Some((ch, topic)) = self.channels.get(&header.channel_id) else {
                    return Ok(());
                };
                let bad = |e: serde_json::Error| {
                    self.err(
                        offset,
                        format!(
                            "{at}: message {} on {topic} is not valid JSON for its schema: {e}",
                            header.sequence
                        ),
                    )
                };
                let (lt, pt) = (header.log_time, header.publish_time);
                let wrap = |msg| Logged {
                    log_time: lt,
                    publish_time: pt,
                    msg,
                };
                match ch {
                    Channel::Frame => {
                        let r: FrameRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.frames.push(wrap(SensorFrame::from(&r)));
                    }
                    Channel::Command | Channel::CommandB => {
                        let r: CommandRec = serde_json::from_slice(&data).map_err(bad)?;
                        let to = if *ch == Channel::Command {
                            &mut log.commands
                        } else {
                            &mut log.commands_b
                        };
                        to.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: ActuatorCommand::from(&r),
                        });
                    }
                    Channel::Estimate => {
                        let r: EstimateRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.estimates.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: r,
                        });
                    }
                    Channel::Status => {
                        let r: StatusRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.statuses.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: ServiceStatus {
                                t_mono_ns: r.t_mono_ns,
                                heartbeat: r.heartbeat,
                                cycles: r.cycles,
                                deadline_misses: r.deadline_misses,
                                last_seq: r.last_seq,
                                pid: r.pid,
                                cycle_p50_us: r.cycle_p50_us.f32(),
                                cycle_p99_us: r.cycle_p99_us.f32(),
                                cycle_max_us: r.cycle_max_us.f32(),
                                kind: r.kind,
                                state: r.state,
                                hw_fault: r.hw_fault,
                                warm: r.warm,
                                _reserved: [0; 4],
                            },
                        });
                    }
                    Channel::Supervisor => {
                        let r: SupervisorRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.supervisor.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: SupervisorState {
                                seq: r.seq,
                                t_mono_ns: r.t_mono_ns,
                                restarts: r.restarts,
                                safe_entries: r.safe_entries,
                                state: r.state,
                                policy: r.policy,
                                reason: r.reason,
                                live_channel: r.live_channel,
                                standby_ok: r.standby_ok,
                                _reserved: [0; 3],
                            },
                        });
                    }
                    Channel::Trace => {
                        let r: TraceRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.traces.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: CycleTrace::from(&r),
                        });
                    }
                    Channel::Fault => {
                        let r: FaultRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.faults.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: FaultCommand::from(&r),
                        });
                    }
                    Channel::Judge => {
                        let r: JudgeRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.judge.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: JudgeCard::from(&r),
                        });
                    }
                    Channel::Operator => {
                        let r: OperatorModeRec = serde_json::from_slice(&data).map_err(bad)?;
                        log.operator_modes.push(Logged {
                            log_time: lt,
                            publish_time: pt,
                            msg: OperatorMode::from(&r),
                        });
                    }
                }
                *log.counts.entry(topic.clone()).or_insert(0) += 1;
            }
            _ => {}
        }
        Ok(())
    }
}

fn opname(op: u8) -> &'static str {
    match op {
        0x01 => "header",
        0x02 => "footer",
        0x03 => "schema",
        0x04 => "channel",
        0x05 => "message",
        0x06 => "chunk",
        0x07 => "message index",
        0x08 => "chunk index",
        0x09 => "attachment",
        0x0a => "attachment index",
        0x0b => "statistics",
        0x0c => "metadata",
        0x0d => "metadata index",
        0x0e => "summary offset",
        0x0f => "data end",
        _ => "unknown",
    }
}

/// Reads the log at `path`.
pub fn read_log(path: &Path, completeness: Completeness) -> Result<Log, ReadError> {
    let bytes = std::fs::read(path).map_err(|e| ReadError {
        file: path.to_path_buf(),
        offset: 0,
        what: format!("cannot read the file: {e}"),
    })?;
    parse_log(path, &bytes, completeness)
}

/// Parses the bytes of a log file named `path` (for messages).
pub fn parse_log(path: &Path, bytes: &[u8], completeness: Completeness) -> Result<Log, ReadError> {
    let mut ctx = Ctx {
        file: path,
        channels: BTreeMap::new(),
        schemas: BTreeMap::new(),
    };
    let mut log = Log::default();
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(ctx.err(0, "not an MCAP file (no MCAP magic at the start)"));
    }
    let mut off = MAGIC.len();
    let mut footer_seen = false;
    let result: Result<(), ReadError> = loop {
        if off == bytes.len() {
            break Err(ctx.err(
                off as u64,
                "the file ends without a footer: it was not closed (logger killed or disk full?)",
            ));
        }
        if bytes.len() - off < 9 {
            break Err(ctx.err(
                off as u64,
                format!(
                    "the file ends inside a record header ({} of 9 bytes)",
                    bytes.len() - off
                ),
            ));
        }
        let op = bytes[off];
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&bytes[off + 1..off + 9]);
        let len = u64::from_le_bytes(len8);
        let body_start = off + 9;
        let avail = (bytes.len() - body_start) as u64;
        if len > avail {
            break Err(ctx.err(
                off as u64,
                format!(
                    "{} record (opcode {op:#04x}) declares {len} bytes but the file ends {avail} bytes later (truncated)",
                    opname(op)
                ),
            ));
        }
        let body = &bytes[body_start..body_start + len as usize];
        let rec = match parse_record(op, body) {
            Ok(r) => r,
            Err(e) => {
                break Err(ctx.err(
                    off as u64,
                    format!("damaged {} record (opcode {op:#04x}): {e}", opname(op)),
                ));
            }
        };
        let here = off as u64;
        off = body_start + len as usize;
        match rec {
            Record::Chunk { header, data } => {
                debug_assert_eq!(op, OP_CHUNK);
                // Decode the whole chunk before taking any of it, so a damaged chunk is dropped
                // whole rather than half-applied.
                let mut staged = Log::default();
                let mut ok = Ok(());
                match ChunkReader::new(header, &data) {
                    Ok(reader) => {
                        for r in reader {
                            match r {
                                Ok(r) => {
                                    if let Err(e) = ctx.apply(r, here, "in chunk", &mut staged) {
                                        ok = Err(e);
                                        break;
                                    }
                                }
                                Err(e) => {
                                    ok = Err(ctx.err(here, format!("damaged chunk: {e}")));
                                    break;
                                }
                            }
                        }
                    }
                    Err(e) => ok = Err(ctx.err(here, format!("unreadable chunk: {e}"))),
                }
                if let Err(e) = ok {
                    break Err(e);
                }
                merge(&mut log, staged);
            }
            Record::Footer(_) => {
                debug_assert_eq!(op, OP_FOOTER);
                footer_seen = true;
                if &bytes[off..] != MAGIC {
                    break Err(ctx.err(
                        off as u64,
                        "the footer is not followed by exactly the MCAP end magic",
                    ));
                }
                break Ok(());
            }
            other => {
                if let Err(e) = ctx.apply(other, here, "at top level", &mut log) {
                    break Err(e);
                }
            }
        }
    };
    match (result, completeness) {
        (Ok(()), _) => {
            debug_assert!(footer_seen);
            Ok(log)
        }
        (Err(e), Completeness::Complete) => Err(e),
        (Err(e), Completeness::UpToDamage) => {
            log.damage = Some(e);
            Ok(log)
        }
    }
}

fn merge(log: &mut Log, s: Log) {
    // Destructured whole, so a field added to `Log` cannot be left out here (the judge's cards
    // once were: they never reached a reader).
    let Log {
        frames,
        commands,
        commands_b,
        estimates,
        statuses,
        supervisor,
        traces,
        faults,
        judge,
        operator_modes,
        schemas,
        counts,
        damage: _,
    } = s;
    log.frames.extend(frames);
    log.commands.extend(commands);
    log.commands_b.extend(commands_b);
    log.estimates.extend(estimates);
    log.statuses.extend(statuses);
    log.supervisor.extend(supervisor);
    log.traces.extend(traces);
    log.faults.extend(faults);
    log.judge.extend(judge);
    log.operator_modes.extend(operator_modes);
    log.schemas.extend(schemas);
    for (k, v) in counts {
        *log.counts.entry(k).or_insert(0) += v;
    }
}
