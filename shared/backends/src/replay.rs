//! `--backend replay FILE`: plays the sensor frames of an osl-logger MCAP recording back through
//! the stack, so the same models and config can be run again on exactly the recorded input.
//!
//! * Frames keep their recorded `seq` and `t_mono_ns`: the policy sees the recorded input bit for
//!   bit, including the time steps between frames (the impedance FSM integrates them). hwio's own
//!   deadline bookkeeping uses its clock, not these stamps.
//! * Playback starts with the first frame the recorded policy answered, and only once the
//!   supervisor has armed the stack (so osl-infer is connected and sees that frame first, as it
//!   did in the recording); frames the policy never saw would change its state. With
//!   `--answered-only` the frames the recorded policy skipped later on (descheduled for a whole
//!   period, it answers only the newest frame) are left out as well, so the policy gets exactly
//!   its recorded input sequence.
//! * Paced at the configured period, or with `--fast` as fast as the stack answers: each frame
//!   then waits (up to [`FAST_COMMAND_WAIT_NS`]) for its command before the next is sent, so no
//!   frame is skipped by a policy that is momentarily slower than the replay.
//! * Actuation is recorded, not executed; the run ends after the last frame.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use osl_msgs::{JointCommand, SensorFrame};
use osl_record::reader::{Completeness, read_log};

use osl_cycle::Backend;

/// How long a `--fast` replay waits for the command answering a frame.
pub const FAST_COMMAND_WAIT_NS: u64 = 1_000_000_000;

/// Recorded frames as an hwio backend.
pub struct ReplayBackend {
    file: PathBuf,
    frames: Vec<SensorFrame>,
    next: usize,
    fast: bool,
    frames_in_file: usize,
    skipped_unanswered: usize,
    actuated: u64,
}

impl ReplayBackend {
    /// Loads `file`; refuses a truncated or damaged file (naming the byte offset) and a file
    /// without sensor frames.
    pub fn load(file: &Path, fast: bool, answered_only: bool) -> anyhow::Result<Self> {
        let log = read_log(file, Completeness::Complete)
            .with_context(|| format!("cannot replay {}", file.display()))?;
        if log.frames.is_empty() {
            bail!(
                "cannot replay {}: it has no messages on osl/sensor/frame",
                file.display()
            );
        }
        let frames_in_file = log.frames.len();
        let first_answered = log.commands.iter().map(|c| c.msg.seq).min();
        let start = first_answered
            .and_then(|s| log.frames.iter().position(|f| f.msg.seq == s))
            .unwrap_or(0);
        let answered: std::collections::BTreeSet<u64> =
            log.commands.iter().map(|c| c.msg.seq).collect();
        let frames: Vec<SensorFrame> = log.frames[start..]
            .iter()
            .map(|f| f.msg)
            .filter(|f| !answered_only || answered.contains(&f.seq))
            .collect();
        if frames.is_empty() {
            bail!(
                "cannot replay {}: none of its frames was answered by the recorded policy",
                file.display()
            );
        }
        Ok(ReplayBackend {
            file: file.to_path_buf(),
            skipped_unanswered: frames_in_file - frames.len(),
            frames,
            next: 0,
            fast,
            frames_in_file,
            actuated: 0,
        })
    }
}

impl Backend for ReplayBackend {
    fn sense(&mut self, frame: &mut SensorFrame) {
        // `finished` ends the run before a call past the end; repeat the last frame if it happens.
        let i = self.next.min(self.frames.len() - 1);
        *frame = self.frames[i];
        self.next += 1;
    }

    fn actuate(&mut self, _knee: &JointCommand, _ankle: &JointCommand, _dt_s: f32) {
        self.actuated += 1;
    }

    fn report(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": "replay",
            "file": self.file,
            "fast": self.fast,
            "frames_in_file": self.frames_in_file,
            "frames_left_out": self.skipped_unanswered,
            "frames_played": self.next.min(self.frames.len()),
            "cycles_actuated": self.actuated,
        })
    }

    fn stamp(&mut self, _frame: &mut SensorFrame, _seq: u64, _now_ns: u64) {
        // Keep the recorded seq and time stamp (see the module docs).
    }

    fn paced(&self) -> bool {
        !self.fast
    }

    fn command_wait_ns(&self, configured_ns: u64) -> u64 {
        if self.fast {
            FAST_COMMAND_WAIT_NS
        } else {
            configured_ns
        }
    }

    fn waits_for_arming(&self) -> bool {
        true
    }

    fn finished(&self) -> bool {
        self.next >= self.frames.len()
    }
}
