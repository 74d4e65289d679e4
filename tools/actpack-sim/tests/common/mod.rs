//! What the integration tests of `osl-actpack-sim` share: its event log and its control socket.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;

/// The events in the simulator's log at `log` so far.
pub fn events(log: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    // The last line may still be being written.
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The first event of the log at `log` that `pred` accepts, waiting up to `timeout`.
pub fn wait_event(log: &Path, timeout: Duration, pred: impl Fn(&Value) -> bool) -> Option<Value> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(e) = events(log).into_iter().find(|e| pred(e)) {
            return Some(e);
        }
        if Instant::now() >= deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Sends one line on the control socket at `control`; the simulator's answer.
pub fn control(control: &Path, line: &str) -> String {
    let mut s = UnixStream::connect(control).expect("control socket");
    writeln!(s, "{line}").expect("write control line");
    let mut answer = String::new();
    BufReader::new(s)
        .read_line(&mut answer)
        .expect("control answer");
    answer.trim().to_string()
}
