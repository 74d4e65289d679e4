//! osl-top end to end: the real monitor in a real terminal (tmux) attached to a running stack shows
//! its processes and a moving frame counter, and keeps working across a restart of the stack.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use osl_system_tests::{Proc, bin, unique_prefix, wait_for};

/// A private tmux server, killed when dropped.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn start(cmd: &str) -> Tmux {
        let socket = format!("osl-top-test-{}", std::process::id());
        let st = Command::new("tmux")
            .args([
                "-L",
                &socket,
                "new-session",
                "-d",
                "-s",
                "top",
                "-x",
                "120",
                "-y",
                "42",
                cmd,
            ])
            .status()
            .expect("tmux runs (the CI script installs it when missing)");
        assert!(st.success(), "tmux new-session failed");
        Tmux { socket }
    }

    fn screen(&self) -> String {
        let out = Command::new("tmux")
            .args(["-L", &self.socket, "capture-pane", "-p", "-t", "top"])
            .output()
            .expect("capture-pane");
        String::from_utf8_lossy(&out.stdout).to_string()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["-L", &self.socket, "kill-server"])
            .status();
    }
}

/// The frame counter in the header line.
fn frames(screen: &str) -> Option<u64> {
    let rest = &screen[screen.find("frames ")? + 7..];
    rest.split_whitespace().next()?.parse().ok()
}

/// The restarts column of a process's row in the processes panel.
fn restarts(screen: &str, process: &str) -> Option<u32> {
    let row = screen
        .lines()
        .find_map(|l| l.trim_start_matches('│').strip_prefix(process))?;
    // pid, state, rate, p50, p99, misses, restarts, ...
    row.split_whitespace().nth(6)?.parse().ok()
}

fn stack(prefix: &str) -> Proc {
    let cfg = osl_system_tests::repo_root().join("rt-config/sim.toml");
    Proc::start(
        &bin("osl-supervisor"),
        &["--config", cfg.to_str().expect("utf-8"), "--prefix", prefix],
    )
}

fn wait_screen(t: &Tmux, what: &str, ok: impl Fn(&str) -> bool) -> String {
    wait_for(Duration::from_secs(20), || {
        let s = t.screen();
        ok(&s).then_some(s)
    })
    .unwrap_or_else(|| panic!("{what}; screen:\n{}", t.screen()))
}

#[test]
fn osl_top_in_tmux_shows_the_stack_and_survives_a_restart() {
    let prefix = unique_prefix("top");
    let top = bin("osl-top");
    let sup = stack(&prefix);
    let t = Tmux::start(&format!("{} --prefix {prefix}", shell_path(&top)));

    let s = wait_screen(&t, "the processes are listed", |s| {
        s.contains("osl-hwio") && s.contains("osl-infer") && s.contains("[ACTIVE]")
    });
    let n0 = frames(&s).expect("frame counter");
    let s = wait_screen(&t, "the frame counter moves", |s| {
        frames(s).is_some_and(|n| n > n0 + 20)
    });
    assert!(
        s.contains("osl-logger") && s.contains("osl-supervisor"),
        "{s}"
    );
    // The simulated leg's gait judge reaches the leg panel over its topic, and its first strides
    // are scored (the demo circuit starts with level walking after 2 s of standing).
    wait_screen(
        &t,
        "the simulator's judge is shown with a scored mode",
        |s| s.contains("well/steady falls") && s.contains("  LW "),
    );

    // Stop the stack: the monitor keeps running and shows the processes gone.
    sup.signal(libc::SIGTERM);
    sup.wait_timeout(Duration::from_secs(20))
        .expect("the stack stops");
    wait_screen(&t, "the processes are shown gone", |s| {
        s.contains("GONE") && s.contains("is gone")
    });

    // A new stack on the same prefix: new pids, and frames flow again on the same screen.
    let sup2 = stack(&prefix);
    // By its row (the events panel can scroll the restart event away behind newer ones).
    let s = wait_screen(&t, "the restarted hwio is picked up", |s| {
        restarts(s, "osl-hwio ").is_some_and(|n| n >= 1) && !s.contains("GONE")
    });
    let n1 = frames(&s).expect("frame counter");
    wait_screen(&t, "frames flow after the restart", |s| {
        frames(s).is_some_and(|n| n > n1 + 20)
    });
    // A clean stop: a SIGKILLed supervisor (what dropping the handle does) leaves hwio running
    // its safe law on purpose (no PDEATHSIG), which in a test would leak a process per run.
    sup2.signal(libc::SIGTERM);
    sup2.wait_timeout(Duration::from_secs(20))
        .expect("the second stack stops");
}

fn shell_path(p: &Path) -> String {
    // Paths of the build tree have no quotes; quote for spaces.
    format!("'{}'", p.display())
}
