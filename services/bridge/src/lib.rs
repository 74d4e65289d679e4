//! `osl-bridge`: the live leg on a laptop. It subscribes to every topic of a stack and serves
//! them with Foxglove's WebSocket protocol, one channel per topic with the MCAP recording's
//! JSON schemas and field names ([`osl_record::record`]), so a Foxglove layout made on a
//! recording works live and the reverse (docs/tools.md, "The live view").
//!
//! **It can never command the leg.** It opens no publisher on any data topic but its own
//! status, and the server advertises no capability: no client publish, no services, no
//! parameters. A client's attempt is answered by the server with an error status.
//!
//! **It never slows the leg.** iceoryx2 publishers do not wait for subscribers; the bridge
//! drains its subscribers on the frame event, encodes JSON off the 10 ms path (its own process),
//! and hands each message to the server. Clients reach the server only through the [`gate`],
//! which checks the token and keeps a bounded queue per client (`[bridge] backlog`): a slow
//! client loses its oldest messages, counted per client.

pub mod gate;

use std::sync::Arc;

use anyhow::Context;
use foxglove::{ChannelBuilder, RawChannel, Schema, WebSocketServer};
use osl_ipc::{Bus, topic};
use osl_msgs::{RunState, ServiceKind};
use osl_record::bus::Topics;
use osl_record::record::{BusMsg, Channel};
use osl_svc::{CommonArgs, StatusReporter};
use serde::Serialize;

/// Per-topic counts of one run.
#[derive(Debug, Default, Clone, Serialize)]
pub struct TopicCounts {
    /// Topic name.
    pub topic: &'static str,
    /// Messages taken off the bus.
    pub received: u64,
    /// Messages handed to the server.
    pub served: u64,
    /// Messages left out by the topic's `[bridge] rate_hz`.
    pub thinned: u64,
}

/// What the bridge writes to `--report` on exit.
#[derive(Debug, Serialize)]
pub struct Report {
    /// `osl-bridge-report/1`.
    pub schema: &'static str,
    /// Address and port it listened on.
    pub address: String,
    /// Port (the one the system gave when `[bridge] port` is 0).
    pub port: u16,
    /// Whether clients had to present a token.
    pub token_required: bool,
    /// Clients connected at the end.
    pub clients_at_end: usize,
    /// Connections refused (no or wrong token, too many clients, not an upgrade).
    pub refused: u64,
    /// Data messages dropped for slow clients, all connections.
    pub dropped: u64,
    /// Per connection (the open ones and the last closed ones).
    pub clients: Vec<gate::ClientCounts>,
    /// Per topic.
    pub topics: Vec<TopicCounts>,
}

/// Thins a topic to at most `hz` messages a second (`None`: every message).
#[derive(Debug, Clone, Copy)]
struct Thinning {
    min_gap_ns: u64,
    last_ns: Option<u64>,
}

impl Thinning {
    fn new(hz: Option<f64>) -> Thinning {
        Thinning {
            min_gap_ns: hz.map_or(0, |hz| (1e9 / hz) as u64),
            last_ns: None,
        }
    }

    /// Whether a message at `now_ns` goes out.
    fn admit(&mut self, now_ns: u64) -> bool {
        let due = self
            .last_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= self.min_gap_ns);
        if due {
            self.last_ns = Some(now_ns);
        }
        due
    }
}

/// One Foxglove channel per topic, in [`Channel::ALL`] order.
fn channels(ctx: &Arc<foxglove::Context>) -> anyhow::Result<Vec<Arc<RawChannel>>> {
    Channel::ALL
        .iter()
        .map(|c| {
            ChannelBuilder::new(c.topic())
                .message_encoding("json")
                .schema(Schema::new(
                    c.schema_name(),
                    "jsonschema",
                    c.schema().into_bytes(),
                ))
                .context(ctx)
                .build_raw()
                .with_context(|| format!("creating the channel of {}", c.topic()))
        })
        .collect()
}

/// The whole process: subscribe, serve until SIGTERM, write the report.
pub fn run(common: &CommonArgs) -> anyhow::Result<()> {
    osl_rt::signals::install_stop_handlers();
    let (cfg, prefix) = osl_svc::load(common)?;
    let name = common.name.as_deref().unwrap_or("osl-bridge");
    osl_svc::apply_rt(&cfg, name);
    let b = &cfg.bridge;
    let bus = Bus::open(&prefix, name).context("setting up the bus")?;
    let topics = Topics::open(&bus, topic::LOGGER_BUFFER).context("subscribing")?;
    let mut status = StatusReporter::open(&bus, ServiceKind::Bridge)?;

    let token = b
        .token(&common.config)
        .map_err(|why| anyhow::anyhow!("[bridge] token_file: {why}"))?;
    // The gate's port first: a taken port fails before anything is served.
    let listener = std::net::TcpListener::bind((b.address.as_str(), b.port))
        .with_context(|| format!("listening on {}:{}", b.address, b.port))?;

    // A context of its own: nothing else in the process logs into these channels.
    let ctx = foxglove::Context::new();
    let chans = channels(&ctx)?;
    // Behind the gate, on loopback only; its own queue never fills since the gate reads it
    // as fast as it writes.
    let server = WebSocketServer::new()
        .name("osl-bridge")
        .bind("127.0.0.1", 0)
        .capabilities([])
        .message_backlog_size(b.backlog)
        .context(&ctx)
        .start_blocking()
        .context("starting the Foxglove server on loopback")?;
    let inner = std::net::SocketAddr::from(([127, 0, 0, 1], server.port()));
    let gate = gate::Gate::start(
        listener,
        inner,
        gate::GateCfg {
            token: token.clone(),
            backlog: b.backlog,
            max_clients: b.max_clients,
        },
    )
    .context("starting the gate")?;
    let port = gate.local_addr().port();
    tracing::info!(
        prefix,
        address = b.address,
        port,
        token = token.is_some(),
        "osl-bridge serving"
    );

    let mut thin: Vec<Thinning> = Channel::ALL
        .iter()
        .map(|c| Thinning::new(b.rate_hz.get(c.topic()).copied()))
        .collect();
    let mut counts: Vec<TopicCounts> = Channel::ALL
        .iter()
        .map(|c| TopicCounts {
            topic: c.topic(),
            ..Default::default()
        })
        .collect();
    let mut json = Vec::with_capacity(4096);
    let (mut heartbeat, mut last_seq, mut last_status) = (0u64, 0u64, 0u64);
    status.publish(RunState::Ready);
    while !osl_rt::signals::stop_requested() {
        topics.wait_frame_until(osl_rt::now_ns() + 10_000_000);
        let now = osl_rt::now_ns();
        topics.drain(|m: BusMsg| {
            let c = m.channel() as usize;
            counts[c].received += 1;
            if let BusMsg::Frame(f) = &m {
                last_seq = f.seq;
            }
            if !thin[c].admit(now) {
                counts[c].thinned += 1;
                return;
            }
            m.to_json(&mut json);
            chans[c].log(&json);
            counts[c].served += 1;
        });
        if now.saturating_sub(last_status) >= 100_000_000 {
            last_status = now;
            heartbeat += 1;
            let served: u64 = counts.iter().map(|c| c.served).sum();
            status.set_counters(heartbeat, served, gate.dropped(), last_seq);
            status.publish(RunState::Ready);
        }
    }
    status.publish(RunState::Stopping);
    let report = Report {
        schema: "osl-bridge-report/1",
        address: b.address.clone(),
        port,
        token_required: token.is_some(),
        clients_at_end: gate.open_clients(),
        refused: gate.refused(),
        dropped: gate.dropped(),
        clients: gate.clients(),
        topics: counts,
    };
    gate.stop();
    server.stop().wait_blocking();
    if let Some(p) = &common.report {
        osl_svc::write_report(p, &report)?;
    }
    tracing::info!("osl-bridge stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_admits_at_most_the_rate_and_everything_without_one() {
        let mut t = Thinning::new(Some(10.0));
        let admitted = (0..100u64).filter(|i| t.admit(i * 10_000_000)).count();
        assert_eq!(admitted, 10, "1 s of 100 Hz at 10 Hz");
        let mut all = Thinning::new(None);
        assert!((0..100u64).all(|i| all.admit(i * 10_000_000)));
    }

    #[test]
    fn every_topic_has_a_channel_with_the_recordings_schema() {
        let ctx = foxglove::Context::new();
        let chans = channels(&ctx).expect("channels");
        assert_eq!(chans.len(), Channel::ALL.len());
        for (ch, c) in chans.iter().zip(Channel::ALL) {
            assert_eq!(ch.topic(), c.topic());
            assert_eq!(ch.message_encoding(), "json");
            let s = ch.schema().expect("a schema");
            assert_eq!(s.name, c.schema_name());
            assert_eq!(s.encoding, "jsonschema");
            assert_eq!(&s.data[..], c.schema().as_bytes());
        }
    }
}
