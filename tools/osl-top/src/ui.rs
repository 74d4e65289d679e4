//! Drawing of the [`App`] state: processes, the leg (state, numbers, charts), events, key help.

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{
    Axis, Block, Borders, Cell, Chart, Clear, Dataset, GraphType, Paragraph, Row, Table,
};

use crate::app::{App, source_name, state_name};
use osl_msgs::{CommandSource, Mode, Phase, RunState, SystemState};

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_else(|| "-".into())
}

fn f1(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into())
}

/// Draws the whole screen.
pub fn draw(f: &mut Frame, app: &App) {
    let n_procs = app.procs.len().max(1) as u16;
    let [head, procs, leg, events, keys] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(n_procs + 3),
        Constraint::Min(12),
        Constraint::Length(8),
        Constraint::Length(1),
    ])
    .areas(f.area());
    draw_header(f, head, app);
    draw_procs(f, procs, app);
    draw_leg(f, leg, app);
    draw_events(f, events, app);
    let keys_text = if app.paused {
        "PAUSED  p resume  q quit  ? help"
    } else {
        "q quit  p pause  c clear events  ? help"
    };
    f.render_widget(Paragraph::new(keys_text), keys);
    if app.help {
        draw_help(f, app);
    }
}

fn draw_header(f: &mut Frame, area: Rect, app: &App) {
    let (state, policy) = match app.supervisor {
        Some(s) => (
            state_name(SystemState::from_u8(s.state)),
            source_name(CommandSource::from_u8(s.policy)),
        ),
        None => ("no supervisor", "-"),
    };
    let style = match app.supervisor.map(|s| SystemState::from_u8(s.state)) {
        Some(SystemState::Active) => Style::new().fg(Color::Green),
        Some(SystemState::Safe | SystemState::Fault) => Style::new().fg(Color::Red),
        _ => Style::new().fg(Color::Yellow),
    };
    let line = Line::from(vec![
        Span::styled(
            format!("osl-top  prefix {}  ", app.prefix),
            Style::new().add_modifier(Modifier::BOLD),
        ),
        Span::styled(format!("[{state}]"), style.add_modifier(Modifier::BOLD)),
        Span::raw(format!(
            "  policy {policy}  frames {}  seq {}  safe entries {}  restarts {}",
            app.frames_seen,
            opt(app.frame.map(|f| f.seq)),
            opt(app.supervisor.map(|s| s.safe_entries)),
            opt(app.supervisor.map(|s| s.restarts)),
        )),
    ]);
    f.render_widget(Paragraph::new(line), area);
}

fn draw_procs(f: &mut Frame, area: Rect, app: &App) {
    let header = Row::new([
        "process", "pid", "state", "rate Hz", "p50 µs", "p99 µs", "misses", "restarts", "CPU %",
        "RSS MiB",
    ])
    .style(Style::new().add_modifier(Modifier::BOLD));
    let rows = app.procs.values().map(|r| {
        let st = r.status;
        let state = if r.gone {
            "GONE".to_string()
        } else {
            match r.state {
                Some(RunState::Starting) => "starting".into(),
                Some(RunState::Ready) => "ready".into(),
                Some(RunState::Stopping) => "stopping".into(),
                None => "alive".into(),
            }
        };
        let style = if r.gone {
            Style::new().fg(Color::Red)
        } else {
            Style::new()
        };
        Row::new(vec![
            Cell::from(r.name.clone()),
            Cell::from(r.pid.to_string()),
            Cell::from(state),
            Cell::from(f1(r.rate_hz)),
            Cell::from(f1(st.map(|s| f64::from(s.cycle_p50_us)))),
            Cell::from(f1(st.map(|s| f64::from(s.cycle_p99_us)))),
            Cell::from(opt(st.map(|s| s.deadline_misses))),
            Cell::from(r.restarts.to_string()),
            Cell::from(f1(r.cpu_pct)),
            Cell::from(f1(r.rss_kib.map(|k| k as f64 / 1024.0))),
        ])
        .style(style)
    });
    let widths = [
        Constraint::Length(16),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(7),
        Constraint::Length(9),
        Constraint::Length(6),
        Constraint::Length(8),
    ];
    let t = Table::new(rows, widths)
        .header(header)
        .block(Block::new().borders(Borders::ALL).title(" processes "));
    f.render_widget(t, area);
}

fn draw_leg(f: &mut Frame, area: Rect, app: &App) {
    let [nums, charts] =
        Layout::horizontal([Constraint::Length(34), Constraint::Min(20)]).areas(area);
    let deg = |r: f32| f64::from(r).to_degrees();
    let mut lines = Vec::new();
    let phase = app.command.map(|c| {
        if c.phase == Phase::Stance as u8 {
            "stance"
        } else {
            "swing"
        }
    });
    lines.push(format!(
        "source {}  phase {}",
        app.command
            .map(|c| source_name(CommandSource::from_u8(c.source)))
            .unwrap_or("-"),
        phase.unwrap_or("-")
    ));
    lines.push(format!("mode   {}", app.mode().abbrev()));
    if let Some(fr) = app.frame {
        lines.push(format!("load   {:7.1} N", fr.axial_load_n));
        lines.push("        measured  commanded".into());
        let cmd = |j: Option<&osl_msgs::JointCommand>| match j {
            Some(j) if j.joint_mode() == Some(osl_msgs::JointMode::Impedance) => {
                format!("{:7.1}", deg(j.pos_rad))
            }
            _ => "      -".into(),
        };
        lines.push(format!(
            "knee   {:7.1}°  {}°",
            deg(fr.knee_pos()),
            cmd(app.command.as_ref().map(|c| &c.knee))
        ));
        lines.push(format!(
            "ankle  {:7.1}°  {}°",
            deg(fr.ankle_pos()),
            cmd(app.command.as_ref().map(|c| &c.ankle))
        ));
    } else {
        lines.push("no frames yet".into());
    }
    if let Some(e) = app.estimate {
        lines.push(format!(
            "torque knee {:6.1} ankle {:6.1} Nm",
            e.tau_cmd_nm[0], e.tau_cmd_nm[1]
        ));
    }
    if let Some(j) = app.judge {
        // The simulator's gait judge: steady strides walking well, falls of any kind, and
        // whether the mode passes (docs/judge.md).
        lines.push(format!("judge {:5.0}s well/steady falls", j.sim_time_s));
        for (m, s) in Mode::WALKING.iter().zip(j.modes) {
            if s.strides == 0 {
                continue;
            }
            lines.push(format!(
                "  {:<3} {:>5}/{:<5} {:>5} {}",
                m.abbrev(),
                s.steady_walks_well,
                s.steady,
                s.buckles + s.trips + s.missed_steps,
                if s.passes == 1 { "pass" } else { "FAIL" }
            ));
        }
    }
    let text: Vec<Line> = lines.into_iter().map(Line::from).collect();
    f.render_widget(
        Paragraph::new(text).block(Block::new().borders(Borders::ALL).title(" leg ")),
        nums,
    );

    let [angles, torques] =
        Layout::vertical([Constraint::Percentage(55), Constraint::Percentage(45)]).areas(charts);
    let h: Vec<_> = app.history.iter().copied().collect();
    let (t0, t1) = match (h.first(), h.last()) {
        (Some(a), Some(b)) if b.t_s > a.t_s => (a.t_s, b.t_s),
        (Some(a), _) => (a.t_s, a.t_s + 1.0),
        _ => (0.0, 1.0),
    };
    let pts = |g: &dyn Fn(&crate::app::Sample) -> Option<f64>| -> Vec<(f64, f64)> {
        h.iter().filter_map(|s| g(s).map(|v| (s.t_s, v))).collect()
    };
    let knee = pts(&|s| Some(s.knee_deg));
    let knee_cmd = pts(&|s| s.knee_cmd_deg);
    let ankle = pts(&|s| Some(s.ankle_deg));
    let kt = pts(&|s| Some(s.knee_tau));
    let at = pts(&|s| Some(s.ankle_tau));
    let bounds = |sets: &[&Vec<(f64, f64)>]| {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for s in sets {
            for (_, v) in s.iter() {
                lo = lo.min(*v);
                hi = hi.max(*v);
            }
        }
        if lo.is_finite() && hi > lo {
            [lo.floor(), hi.ceil()]
        } else {
            [-1.0, 1.0]
        }
    };
    let ab = bounds(&[&knee, &knee_cmd, &ankle]);
    let tb = bounds(&[&kt, &at]);
    let axis_y = |b: [f64; 2], unit: &str| {
        Axis::default()
            .bounds(b)
            .labels([format!("{:.0}{unit}", b[0]), format!("{:.0}{unit}", b[1])])
    };
    let xa = || {
        Axis::default()
            .bounds([t0, t1])
            .labels([format!("{t0:.1}s"), format!("{t1:.1}s")])
    };
    render_chart(
        f,
        angles,
        " angles: knee measured / commanded, ankle (deg) ",
        vec![
            ("knee", Color::Cyan, knee.as_slice()),
            ("knee cmd", Color::Yellow, knee_cmd.as_slice()),
            ("ankle", Color::Magenta, ankle.as_slice()),
        ],
        xa(),
        axis_y(ab, "°"),
    );
    render_chart(
        f,
        torques,
        " commanded torque (Nm) ",
        vec![
            ("knee", Color::Cyan, kt.as_slice()),
            ("ankle", Color::Magenta, at.as_slice()),
        ],
        xa(),
        axis_y(tb, ""),
    );
}

/// One line of a chart: legend name, colour, points.
type Series<'a> = (&'static str, Color, &'a [(f64, f64)]);

fn render_chart(f: &mut Frame, area: Rect, title: &str, sets: Vec<Series<'_>>, x: Axis, y: Axis) {
    let ds: Vec<Dataset> = sets
        .into_iter()
        .map(|(name, c, d)| {
            Dataset::default()
                .name(name)
                .marker(Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::new().fg(c))
                .data(d)
        })
        .collect();
    let chart = Chart::new(ds)
        .block(Block::new().borders(Borders::ALL).title(title.to_string()))
        .x_axis(x)
        .y_axis(y);
    f.render_widget(chart, area);
}

fn draw_events(f: &mut Frame, area: Rect, app: &App) {
    let n = area.height.saturating_sub(2) as usize;
    let lines: Vec<Line> = app
        .events
        .iter()
        .rev()
        .take(n)
        .map(|(t, e)| Line::from(format!("{t}  {e}")))
        .collect();
    f.render_widget(
        Paragraph::new(lines).block(
            Block::new()
                .borders(Borders::ALL)
                .title(" events (newest first) "),
        ),
        area,
    );
}

fn draw_help(f: &mut Frame, _app: &App) {
    let a = f.area();
    let w = 58.min(a.width);
    let h = 11.min(a.height);
    let r = Rect::new(a.x + (a.width - w) / 2, a.y + (a.height - h) / 2, w, h);
    let text = vec![
        Line::from("osl-top attaches read-only: it only subscribes."),
        Line::from(""),
        Line::from("q / Esc   quit"),
        Line::from("p         pause / resume the display"),
        Line::from("c         clear the event list"),
        Line::from("?         this help"),
        Line::from(""),
        Line::from("rate: loop rate from status; p50/p99: cycle compute time;"),
        Line::from("GONE: no status or node for 1 s (comes back by itself)."),
    ];
    f.render_widget(Clear, r);
    f.render_widget(
        Paragraph::new(text).block(Block::new().borders(Borders::ALL).title(" keys ")),
        r,
    );
}
