//! `osl-top --prefix NAME`: attaches to the stack `NAME` and shows it live (see the library).

use std::collections::BTreeMap;
use std::time::{Duration, Instant, SystemTime};

use anyhow::Context;
use clap::Parser;
use osl_ipc::{Bus, topic};
use osl_msgs::{ActuatorCommand, Estimate, JudgeCard, SensorFrame, ServiceStatus, SupervisorState};
use osl_top::app::App;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind};

/// Command line of osl-top.
#[derive(Debug, Parser)]
#[command(name = "osl-top", about = "Live read-only monitor of an osl-rt stack")]
struct Cli {
    /// iceoryx2 stack prefix of the stack to watch.
    #[arg(long, default_value = "osl")]
    prefix: String,
    /// Screen refresh period, ms.
    #[arg(long, default_value_t = 100)]
    refresh_ms: u64,
}

fn wall() -> String {
    // "2026-01-02T03:04:05.678Z" -> "03:04:05.678"
    let s = humantime::format_rfc3339_millis(SystemTime::now()).to_string();
    s.get(11..23).unwrap_or(&s).to_string()
}

/// CPU time (clock ticks) and RSS (KiB) of `pid` from /proc.
fn proc_usage(pid: u32) -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the parenthesised command name, which may itself contain spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    let statm = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as u64;
    Some((ticks, pages * page / 1024))
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let bus = Bus::open(&cli.prefix, "osl-top").context("attaching to the stack")?;
    let frames = bus.subscriber::<SensorFrame>(&topic::SENSOR_FRAME)?;
    let commands = bus.subscriber::<ActuatorCommand>(&topic::COMMAND)?;
    let estimates = bus.subscriber::<Estimate>(&topic::ESTIMATE)?;
    let status = bus.subscriber::<ServiceStatus>(&topic::STATUS)?;
    let supervisor = bus.subscriber::<SupervisorState>(&topic::SUPERVISOR_STATE)?;
    let judge = bus.subscriber::<JudgeCard>(&topic::JUDGE)?;
    let me = std::process::id();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;

    let mut app = App::new(&cli.prefix);
    let mut shown = app.clone();
    let mut cpu_prev: BTreeMap<u32, (u64, Instant)> = BTreeMap::new();
    let mut last_nodes = Instant::now() - Duration::from_secs(1);
    let mut terminal = ratatui::init();
    let result = (|| -> anyhow::Result<()> {
        loop {
            let now = osl_rt::now_ns();
            let w = wall();
            frames.update_connections();
            commands.update_connections();
            estimates.update_connections();
            status.update_connections();
            supervisor.update_connections();
            judge.update_connections();
            // Commands and estimates first, so each frame's chart sample pairs with the newest.
            while let Ok(Some(c)) = commands.try_recv() {
                app.on_command(&c);
            }
            while let Ok(Some(e)) = estimates.try_recv() {
                app.on_estimate(&e);
            }
            while let Ok(Some(f)) = frames.try_recv() {
                app.on_frame(&f);
            }
            while let Ok(Some(s)) = status.try_recv() {
                app.on_status(&s, now, &w);
            }
            while let Ok(Some(s)) = supervisor.try_recv() {
                app.on_supervisor(&s, &w);
            }
            while let Ok(Some(j)) = judge.try_recv() {
                app.on_judge(&j);
            }
            if last_nodes.elapsed() >= Duration::from_millis(500) {
                last_nodes = Instant::now();
                for n in osl_ipc::list_alive(&cli.prefix).unwrap_or_default() {
                    if n.pid as u32 != me {
                        app.on_node(&n.name, n.pid as u32, now, &w);
                    }
                }
                let pids: Vec<u32> = app
                    .procs
                    .values()
                    .filter(|r| !r.gone)
                    .map(|r| r.pid)
                    .collect();
                for pid in pids {
                    if let Some((ticks, rss)) = proc_usage(pid) {
                        let t = Instant::now();
                        if let Some((pt, pi)) = cpu_prev.insert(pid, (ticks, t)) {
                            let dt = t.duration_since(pi).as_secs_f64();
                            if dt > 0.0 {
                                let pct = (ticks.saturating_sub(pt)) as f64 / hz / dt * 100.0;
                                app.on_usage(pid, pct, rss);
                            }
                        }
                    }
                }
            }
            app.tick(now, &w);
            if !app.paused {
                shown = app.clone();
            }
            shown.paused = app.paused;
            shown.help = app.help;
            terminal.draw(|f| osl_top::ui::draw(f, &shown))?;
            if event::poll(Duration::from_millis(cli.refresh_ms))?
                && let Event::Key(k) = event::read()?
                && k.kind == KeyEventKind::Press
            {
                match k.code {
                    KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                    KeyCode::Char('p') => app.paused = !app.paused,
                    KeyCode::Char('c') => app.events.clear(),
                    KeyCode::Char('?') => app.help = !app.help,
                    _ => {}
                }
            }
        }
    })();
    ratatui::restore();
    result
}
