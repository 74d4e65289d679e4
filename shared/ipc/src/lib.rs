//! The only crate of osl-rt that calls iceoryx2.
//!
//! * A [`Bus`] is one process's node on one *stack*: a stack is identified by a prefix, which
//!   becomes the iceoryx2 file prefix and selects a private root directory, so two stacks (or two
//!   tests) on one machine never see each other's services.
//! * Every data topic is a publish-subscribe service paired with an event service of the same
//!   name: [`Publisher::send`] publishes and notifies, [`Subscriber::wait_until`] blocks on the
//!   event with an absolute deadline instead of polling.
//! * Topic QoS is defined once here ([`topic`]), so both sides of a topic always open it with
//!   compatible settings.
//! * On start, nodes left behind by crashed processes of the same stack are cleaned up, and port
//!   creation retries after a cleanup when a dead predecessor still holds the slot.

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

pub use iceoryx2::prelude::ZeroCopySend;

/// Longest prefix accepted: iceoryx2 puts it in front of every shared-memory file name.
pub const MAX_PREFIX_LEN: usize = 24;

/// Errors of the bus. Each names what it was doing and on which topic.
#[derive(Debug, Clone, thiserror::Error)]
pub enum IpcError {
    /// The prefix is empty, too long or has characters a file name cannot have.
    #[error("invalid stack prefix {prefix:?}: {why}")]
    BadPrefix {
        /// The offending prefix.
        prefix: String,
        /// Why it is refused.
        why: &'static str,
    },
    /// Creating the node failed.
    #[error("cannot create iceoryx2 node {node:?}: {detail}")]
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// Opening or creating a service failed.
    #[error("cannot open topic {topic:?}: {detail}")]
    Service {
        /// Topic name.
        topic: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// Creating a port failed.
    #[error("cannot create {what} on topic {topic:?}: {detail}")]
    Port {
        /// Port role.
        what: &'static str,
        /// Topic name.
        topic: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// Sending, receiving or waiting failed at run time.
    #[error("{what} failed on topic {topic:?}: {detail}")]
    Io {
        /// Operation.
        what: &'static str,
        /// Topic name.
        topic: &'static str,
        /// iceoryx2's error (static text: the 10 ms path must not format).
        detail: &'static str,
    },
}

/// Quality of service of one topic, fixed when the service is created.
#[derive(Debug, Clone, Copy)]
pub struct Topic {
    /// Service name (see `osl_msgs::topics`).
    pub name: &'static str,
    /// Name of the paired event service: the topic's own name, except for the second command
    /// channel, which notifies on the first one's so hwio waits on one event for both.
    pub event: &'static str,
    /// Most publishers allowed (1 on control topics: nobody else can command the leg).
    pub max_publishers: usize,
    /// Most subscribers allowed (room for the logger and monitors).
    pub max_subscribers: usize,
    /// Samples kept per subscriber by default; the oldest is overwritten when full (latest wins).
    pub buffer: usize,
    /// Largest buffer a subscriber may ask for ([`Bus::subscriber_with_buffer`]); fixed in the
    /// service, so every process opens the topic with the same value (the logger needs more room
    /// than the control loop to ride out a slow disk write without losing samples).
    pub max_buffer: usize,
    /// Samples a late-joining subscriber gets on connection.
    pub history: usize,
}

/// QoS of every osl-rt topic.
pub mod topic {
    use super::Topic;
    use osl_msgs::topics;

    /// Buffer of the logger's subscribers: 2.5 s of frames at 100 Hz, so a stalled disk write or a
    /// descheduled logger loses nothing (publishers never block: a full buffer overwrites).
    pub const LOGGER_BUFFER: usize = 256;

    /// Sensor frames: one writer (hwio); a small buffer since only the newest frame matters to
    /// control, the logger keeps up at 100 Hz.
    pub const SENSOR_FRAME: Topic = Topic {
        name: topics::SENSOR_FRAME,
        event: topics::SENSOR_FRAME,
        max_publishers: 1,
        max_subscribers: 8,
        buffer: 8,
        max_buffer: LOGGER_BUFFER,
        history: 0,
    };
    /// Actuator commands of inference channel 0: one writer (the infer on that channel), so
    /// nothing else can command the leg.
    pub const COMMAND: Topic = Topic {
        name: topics::COMMAND,
        event: topics::COMMAND,
        max_publishers: 1,
        max_subscribers: 8,
        buffer: 4,
        max_buffer: LOGGER_BUFFER,
        history: 0,
    };
    /// Actuator commands of inference channel 1 (a hot standby): one writer; notifies on
    /// [`COMMAND`]'s event service.
    pub const COMMAND_B: Topic = Topic {
        name: topics::COMMAND_B,
        ..COMMAND
    };
    /// The command topic of each inference channel, by channel number.
    pub const COMMANDS: [Topic; 2] = [COMMAND, COMMAND_B];
    /// Estimates: written by the live infer (a hot standby holds a publisher but sends nothing).
    pub const ESTIMATE: Topic = Topic {
        name: topics::ESTIMATE,
        event: topics::ESTIMATE,
        max_publishers: 2,
        max_subscribers: 8,
        buffer: 8,
        max_buffer: LOGGER_BUFFER,
        history: 0,
    };
    /// Service status: every service writes.
    pub const STATUS: Topic = Topic {
        name: topics::STATUS,
        event: topics::STATUS,
        max_publishers: 8,
        max_subscribers: 8,
        buffer: 32,
        max_buffer: LOGGER_BUFFER,
        history: 0,
    };
    /// Supervisor state: one writer; history 1 so a (re)starting hwio learns the state at once.
    pub const SUPERVISOR_STATE: Topic = Topic {
        name: topics::SUPERVISOR_STATE,
        event: topics::SUPERVISOR_STATE,
        max_publishers: 1,
        max_subscribers: 8,
        buffer: 2,
        max_buffer: LOGGER_BUFFER,
        history: 1,
    };
    /// hwio's per-cycle trace: one writer; buffer for 160 ms so a reader polling every few
    /// milliseconds (supervisor, fault harness) sees every cycle.
    pub const CYCLE_TRACE: Topic = Topic {
        name: topics::CYCLE_TRACE,
        event: topics::CYCLE_TRACE,
        max_publishers: 1,
        max_subscribers: 8,
        buffer: 16,
        max_buffer: LOGGER_BUFFER,
        history: 0,
    };
    /// The simulator's gait judge: one writer (hwio on the simulated backend); history 1 so a
    /// monitor attaching late shows the scorecard at once.
    pub const JUDGE: Topic = Topic {
        name: topics::JUDGE,
        event: topics::JUDGE,
        max_publishers: 1,
        max_subscribers: 8,
        buffer: 2,
        max_buffer: LOGGER_BUFFER,
        history: 1,
    };
    /// Fault-injection requests: no history, so a restarted service never replays an old fault.
    pub const FAULT: Topic = Topic {
        name: topics::FAULT,
        event: topics::FAULT,
        max_publishers: 2,
        max_subscribers: 4,
        buffer: 4,
        max_buffer: LOGGER_BUFFER,
        history: 0,
    };
    /// The experimenter's mode choice: history 1, so an infer that (re)starts while `osl-mode`
    /// holds its choice gets it at once.
    pub const OPERATOR_MODE: Topic = Topic {
        name: topics::OPERATOR_MODE,
        event: topics::OPERATOR_MODE,
        max_publishers: 2,
        max_subscribers: 8,
        buffer: 2,
        max_buffer: LOGGER_BUFFER,
        history: 1,
    };
}

/// A node of this process on one stack.
pub struct Bus {
    node: Node<ipc::Service>,
    config: Config,
    prefix: String,
}

/// A node seen on the stack.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// Node name (our processes use their binary name).
    pub name: String,
    /// Owning process.
    pub pid: i32,
}

fn check_prefix(prefix: &str) -> Result<(), IpcError> {
    let bad = |why| {
        Err(IpcError::BadPrefix {
            prefix: prefix.to_string(),
            why,
        })
    };
    if prefix.is_empty() {
        return bad("it is empty");
    }
    if prefix.len() > MAX_PREFIX_LEN {
        return bad("it is longer than 24 characters");
    }
    if !prefix
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        return bad("only ASCII letters, digits, '_' and '-' are allowed");
    }
    Ok(())
}

/// iceoryx2 configuration of the stack `prefix`: its own file prefix and its own root directory
/// under the system temporary directory.
pub fn stack_config(prefix: &str) -> Result<Config, IpcError> {
    check_prefix(prefix)?;
    let mut cfg = Config::default();
    let root = std::env::temp_dir().join("osl-rt").join(prefix);
    let root_s = format!("{}/", root.display());
    let path = Path::new(root_s.as_bytes()).map_err(|_| IpcError::BadPrefix {
        prefix: prefix.to_string(),
        why: "the root directory path is not valid for iceoryx2",
    })?;
    cfg.global.set_root_path(&path);
    let file_prefix = format!("{prefix}_");
    cfg.global.prefix = FileName::new(file_prefix.as_bytes()).map_err(|_| IpcError::BadPrefix {
        prefix: prefix.to_string(),
        why: "not a valid file name prefix",
    })?;
    Ok(cfg)
}

fn iox_err(e: impl Debug) -> String {
    format!("{e:?}")
}

/// The error of naming or opening one of `t`'s services, from iceoryx2's (the same for the
/// publish-subscribe service and the event service paired with it).
fn service_err<E: Debug>(t: &Topic) -> impl FnOnce(E) -> IpcError {
    let topic = t.name;
    move |e| IpcError::Service {
        topic,
        detail: iox_err(e),
    }
}

/// The error of creating a `what` port on `t`, from iceoryx2's.
fn port_err<E: Debug>(what: &'static str, t: &Topic) -> impl FnOnce(E) -> IpcError {
    let topic = t.name;
    move |e| IpcError::Port {
        what,
        topic,
        detail: iox_err(e),
    }
}

impl Bus {
    /// Creates this process's node `node_name` on the stack `prefix`, after removing whatever
    /// crashed processes of the same stack left behind.
    pub fn open(prefix: &str, node_name: &str) -> Result<Bus, IpcError> {
        // iceoryx2 logs through its own logger; warnings only, so normal runs stay quiet.
        set_log_level_from_env_or(LogLevel::Error);
        let config = stack_config(prefix)?;
        cleanup_dead_nodes(&config);
        let name = NodeName::new(node_name).map_err(|e| IpcError::Node {
            node: node_name.to_string(),
            detail: iox_err(e),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // Our processes handle SIGTERM/SIGINT themselves (osl_rt::signals) so shutdown is
            // one code path; iceoryx2's handler would only matter for Node::wait, which we never use.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::Node {
                node: node_name.to_string(),
                detail: iox_err(e),
            })?;
        Ok(Bus {
            node,
            config,
            prefix: prefix.to_string(),
        })
    }

    /// The stack prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Every live node of the stack other than this one.
    pub fn other_alive_nodes(&self) -> Vec<NodeInfo> {
        let own = *self.node.id();
        alive_nodes(&self.config)
            .into_iter()
            .filter(|(id, _)| *id != own)
            .map(|(_, n)| n)
            .collect()
    }

    /// The live nodes with a subscriber on `p`'s topic (one entry per subscriber). Lets a sender
    /// check that the intended receiver listens, when other subscribers (the logger, monitors)
    /// would make a count of receivers meaningless. Not for the 10 ms path: it allocates.
    pub fn subscriber_nodes<T: Debug + ZeroCopySend + Copy>(
        &self,
        p: &Publisher<T>,
    ) -> Vec<NodeInfo> {
        let mut ids = Vec::new();
        p.factory.dynamic_config().list_subscribers(|d| {
            ids.push(d.node_id);
            CallbackProgression::Continue
        });
        let alive = alive_nodes(&self.config);
        ids.iter()
            .filter_map(|id| alive.iter().find(|(a, _)| a == id).map(|(_, n)| n.clone()))
            .collect()
    }

    /// The live nodes with a publisher on `t` (one entry per publisher): who can write a topic.
    /// Not for the 10 ms path: it allocates.
    pub fn publisher_nodes<T: Debug + ZeroCopySend + Copy>(
        &self,
        t: &Topic,
    ) -> Result<Vec<NodeInfo>, IpcError> {
        let f = self.pubsub::<T>(t)?;
        let mut ids = Vec::new();
        f.dynamic_config().list_publishers(|d| {
            ids.push(d.node_id);
            CallbackProgression::Continue
        });
        let alive = alive_nodes(&self.config);
        Ok(ids
            .iter()
            .filter_map(|id| alive.iter().find(|(a, _)| a == id).map(|(_, n)| n.clone()))
            .collect())
    }

    fn pubsub<T: Debug + ZeroCopySend>(
        &self,
        t: &Topic,
    ) -> Result<PubSubFactory<ipc::Service, T, ()>, IpcError> {
        let name = ServiceName::new(t.name).map_err(service_err(t))?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(t.max_publishers)
            .max_subscribers(t.max_subscribers)
            .subscriber_max_buffer_size(t.max_buffer.max(t.buffer))
            .history_size(t.history)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(service_err(t))
    }

    fn event(
        &self,
        t: &Topic,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
        let name = ServiceName::new(t.event).map_err(service_err(t))?;
        self.node
            .service_builder(&name)
            .event()
            // +3: the two command channels share one event service, and a crashed sender's
            // notifier may linger until the next cleanup.
            .max_notifiers(t.max_publishers.max(1) + 3)
            .max_listeners(t.max_subscribers + 2)
            .open_or_create()
            .map_err(service_err(t))
    }

    /// The `what` port (notifier or listener) that `create` makes on `t`'s event service: every
    /// data port is paired with one, opened and reported the same way on either end.
    fn event_port<P, E: Debug>(
        &self,
        t: &Topic,
        what: &'static str,
        create: impl FnOnce(
            &iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
        ) -> Result<P, E>,
    ) -> Result<P, IpcError> {
        let event = self.event(t)?;
        create(&event).map_err(port_err(what, t))
    }

    /// A publisher on `t`, with its notifier.
    pub fn publisher<T: Debug + ZeroCopySend + Copy>(
        &self,
        t: &Topic,
    ) -> Result<Publisher<T>, IpcError> {
        let factory = self.pubsub::<T>(t)?;
        let publisher = retry_after_cleanup(&factory, || factory.publisher_builder().create())
            .map_err(port_err("publisher", t))?;
        let notifier = self.event_port(t, "notifier", |e| e.notifier_builder().create())?;
        Ok(Publisher {
            topic: t.name,
            factory,
            publisher,
            notifier,
        })
    }

    /// A subscriber on `t`, with its listener.
    pub fn subscriber<T: Debug + ZeroCopySend + Copy>(
        &self,
        t: &Topic,
    ) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with_buffer(t, t.buffer)
    }

    /// A subscriber on `t` keeping up to `buffer` unread samples (at most `t.max_buffer`).
    pub fn subscriber_with_buffer<T: Debug + ZeroCopySend + Copy>(
        &self,
        t: &Topic,
        buffer: usize,
    ) -> Result<Subscriber<T>, IpcError> {
        if buffer == 0 || buffer > t.max_buffer.max(t.buffer) {
            return Err(IpcError::Port {
                what: "subscriber",
                topic: t.name,
                detail: format!(
                    "buffer of {buffer} samples requested, the topic allows 1 to {}",
                    t.max_buffer.max(t.buffer)
                ),
            });
        }
        let factory = self.pubsub::<T>(t)?;
        let subscriber = retry_after_cleanup(&factory, || {
            factory.subscriber_builder().buffer_size(buffer).create()
        })
        .map_err(port_err("subscriber", t))?;
        let listener = self.event_port(t, "listener", |e| e.listener_builder().create())?;
        Ok(Subscriber {
            topic: t.name,
            factory,
            subscriber,
            listener,
        })
    }
}

/// Port creation can fail right after a crash because the dead process still holds the slot;
/// cleaning the dead nodes of that service frees it.
fn retry_after_cleanup<P, E: Debug, T: Debug + ZeroCopySend>(
    factory: &PubSubFactory<ipc::Service, T, ()>,
    mut create: impl FnMut() -> Result<P, E>,
) -> Result<P, E> {
    for _ in 0..4 {
        match create() {
            Ok(p) => return Ok(p),
            Err(_) => {
                factory.blocking_cleanup_dead_nodes(Duration::from_millis(20));
            }
        }
    }
    create()
}

fn alive_nodes(config: &Config) -> Vec<(iceoryx2::identifiers::UniqueNodeId, NodeInfo)> {
    let mut out = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(view) = &state
            && let Some(d) = view.details()
        {
            out.push((
                *view.id(),
                NodeInfo {
                    name: d.name().as_str().to_string(),
                    pid: d.process_id().value(),
                },
            ));
        }
        CallbackProgression::Continue
    });
    out
}

/// Removes the resources of every dead node of the stack; returns how many were removed.
fn cleanup_dead_nodes(config: &Config) -> usize {
    let mut dead = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    dead.into_iter()
        .map(|v| v.try_remove_stale_resources().is_ok() as usize)
        .sum()
}

/// Every live node of the stack `prefix` (for "is another stack running here?" checks and monitors).
pub fn list_alive(prefix: &str) -> Result<Vec<NodeInfo>, IpcError> {
    let cfg = stack_config(prefix)?;
    Ok(alive_nodes(&cfg).into_iter().map(|(_, n)| n).collect())
}

/// Removes what dead processes of stack `prefix` left behind; returns the number of nodes removed.
pub fn cleanup_stack(prefix: &str) -> Result<usize, IpcError> {
    let cfg = stack_config(prefix)?;
    Ok(cleanup_dead_nodes(&cfg))
}

thread_local! {
    static SAMPLES_SENT: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// Samples this thread has published so far, on every topic.
///
/// iceoryx2 0.10 allocates one small reference-counted block (48 bytes, freed again by the send)
/// per loaned sample; allocation tests use this count to check that those loans are the only
/// allocations of a cycle.
pub fn samples_sent_by_this_thread() -> u64 {
    SAMPLES_SENT.with(|n| n.get())
}

/// Publishing side of a topic.
pub struct Publisher<T: Debug + ZeroCopySend + 'static> {
    topic: &'static str,
    factory: PubSubFactory<ipc::Service, T, ()>,
    publisher: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Publisher<T> {
    /// Publishes a copy of `value` and wakes the topic's listeners; returns the number of
    /// subscribers reached.
    pub fn send(&self, value: &T) -> Result<usize, IpcError> {
        SAMPLES_SENT.with(|n| n.set(n.get() + 1));
        let n = self.publisher.send_copy(*value).map_err(|_| IpcError::Io {
            what: "send",
            topic: self.topic,
            detail: "publisher could not deliver the sample",
        })?;
        self.notifier.notify().map_err(|_| IpcError::Io {
            what: "notify",
            topic: self.topic,
            detail: "event notification failed",
        })?;
        Ok(n)
    }

    /// Number of subscribers currently connected to the topic.
    pub fn subscribers(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }

    /// Connects to subscribers that appeared since the last send.
    pub fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }
}

/// A bounded window in which [`Subscriber::wait_scheduled`] polls instead of sleeping: from
/// shortly before the input is due to a little after (absolute `CLOCK_MONOTONIC` ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PollWindow {
    /// Stop sleeping and start polling here.
    pub from_ns: u64,
    /// Stop polling here; a later input is waited for on its event.
    pub until_ns: u64,
}

impl PollWindow {
    /// The window around an input due at `due_ns`: from `lead_ns` before it to `after_ns` past it.
    pub fn around(due_ns: u64, lead_ns: u64, after_ns: u64) -> PollWindow {
        PollWindow {
            from_ns: due_ns.saturating_sub(lead_ns),
            until_ns: due_ns.saturating_add(after_ns),
        }
    }
}

/// When the next input of a periodic publisher is due (the [`PollWindow`]'s place). hwio publishes
/// on an absolute grid plus a delay that varies (sensing, its own wake-up), so the last frame's
/// time plus a period is late whenever that frame was; the latest inputs' times projected onto
/// the next seq, at their earliest, are not. Fixed size: no allocation.
#[derive(Debug, Default, Clone, Copy)]
pub struct ArrivalSchedule {
    /// (seq, sent) of the latest frames, a ring.
    seen: [(u64, u64); 16],
    n: usize,
}

impl ArrivalSchedule {
    /// A frame `seq` was sent at `sent_ns`. A seq that goes back (a restarted hwio) starts over.
    pub fn record(&mut self, seq: u64, sent_ns: u64) {
        if self.n > 0 && seq <= self.seen[(self.n - 1) % self.seen.len()].0 {
            self.n = 0;
        }
        self.seen[self.n % self.seen.len()] = (seq, sent_ns);
        self.n += 1;
    }

    /// When frame `last seq + 1` is due, given the period; None before any frame.
    pub fn next_due(&self, period_ns: u64) -> Option<u64> {
        let k = self.n.min(self.seen.len());
        let next = self.seen[(self.n.checked_sub(1)?) % self.seen.len()].0 + 1;
        self.seen[..k]
            .iter()
            .map(|&(seq, sent)| sent + (next - seq) * period_ns)
            .min()
    }
}

/// What scheduled waits cost and how they ended; a process reports these at exit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct WaitStats {
    /// Calls of [`Subscriber::wait_scheduled`].
    pub waits: u64,
    /// The input was found by polling (no kernel wake-up after it arrived).
    pub by_poll: u64,
    /// The input woke the process through its event: early (before the window) or late (after).
    pub by_event: u64,
    /// Nothing came before the deadline.
    pub timed_out: u64,
    /// Time spent spinning in poll windows, ns: the CPU that polling costs.
    pub spin_ns: u64,
}

/// Outcome of [`Subscriber::wait_until`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one notification arrived (samples may be waiting).
    Notified,
    /// The deadline passed without a notification.
    Deadline,
}

/// Receiving side of a topic.
pub struct Subscriber<T: Debug + ZeroCopySend + 'static> {
    topic: &'static str,
    factory: PubSubFactory<ipc::Service, T, ()>,
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Subscriber<T> {
    /// The oldest unread sample, if any.
    pub fn try_recv(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s)),
            Ok(None) => Ok(None),
            Err(_) => Err(IpcError::Io {
                what: "receive",
                topic: self.topic,
                detail: "subscriber could not receive",
            }),
        }
    }

    /// Drains the buffer and returns the newest sample with the number of samples drained
    /// (older ones are overwritten by design on control topics).
    pub fn latest(&self) -> Result<(Option<T>, usize), IpcError> {
        let mut last = None;
        let mut n = 0;
        while let Some(v) = self.try_recv()? {
            last = Some(v);
            n += 1;
        }
        Ok((last, n))
    }

    /// Blocks until a notification arrives or CLOCK_MONOTONIC reaches `deadline_ns`.
    /// Never blocks past the deadline; returns at once when it has passed.
    ///
    /// Waits with `ppoll` on the listener's socket rather than iceoryx2's `timed_wait`: the latter
    /// sets `SO_RCVTIMEO`, which the kernel rounds up to a whole scheduler tick (4 ms at HZ=250)
    /// and which means "wait forever" for a remainder below 1 µs — neither is acceptable on the
    /// 10 ms path.
    pub fn wait_until(&self, deadline_ns: u64) -> Result<Wake, IpcError> {
        let err = IpcError::Io {
            what: "wait",
            topic: self.topic,
            detail: "listener wait failed",
        };
        // SAFETY: the descriptor belongs to our listener and stays open while we borrow it.
        let fd = unsafe { self.listener.file_descriptor().native_handle() };
        loop {
            if self.listener.try_wait(|_| {}).map_err(|_| err.clone())? > 0 {
                return Ok(Wake::Notified);
            }
            let now = osl_rt::now_ns();
            if now >= deadline_ns {
                return Ok(Wake::Deadline);
            }
            let rem = deadline_ns - now;
            let ts = libc::timespec {
                tv_sec: (rem / 1_000_000_000) as libc::time_t,
                tv_nsec: (rem % 1_000_000_000) as libc::c_long,
            };
            let mut pfd = libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
            let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
            if rc < 0 && std::io::Error::last_os_error().raw_os_error() != Some(libc::EINTR) {
                return Err(err);
            }
            // Readable, timed out or interrupted: the loop head consumes or checks the deadline.
        }
    }

    /// Consumes the notifications pending on the event (e.g. that of an input already taken by
    /// polling), so that the next [`Subscriber::wait_until`] sleeps until a new one.
    pub fn drain_notifications(&self) -> Result<(), IpcError> {
        self.listener
            .try_wait(|_| {})
            .map(drop)
            .map_err(|_| IpcError::Io {
                what: "wait",
                topic: self.topic,
                detail: "listener wait failed",
            })
    }

    /// True when a sample is waiting to be received (it is not taken).
    pub fn has_samples(&self) -> Result<bool, IpcError> {
        self.subscriber.has_samples().map_err(|_| IpcError::Io {
            what: "peek",
            topic: self.topic,
            detail: "subscriber could not reach its publishers",
        })
    }

    /// Waits for an input that is due at a known time (docs/architecture.md §2): sleeps on the
    /// event until `window.from_ns` (an early input still wakes it), then polls `ready` until
    /// `window.until_ns`, then sleeps on the event again until `deadline_ns`. Never past the
    /// deadline. `ready` says whether the input is there (e.g. [`Subscriber::has_samples`] of
    /// this and a sibling subscriber that notifies the same event); `stats` counts the outcome
    /// and the time spun.
    ///
    /// An input found by polling leaves its notification pending; the next call drains it first,
    /// so it does not end the next sleep early.
    pub fn wait_scheduled(
        &self,
        window: PollWindow,
        deadline_ns: u64,
        mut ready: impl FnMut() -> bool,
        stats: &mut WaitStats,
    ) -> Result<Wake, IpcError> {
        stats.waits += 1;
        self.drain_notifications()?;
        // Checked after the drain: an input that came before it is seen here, one after it
        // notifies again.
        if ready() {
            stats.by_poll += 1;
            return Ok(Wake::Notified);
        }
        let from = window.from_ns.min(deadline_ns);
        if osl_rt::now_ns() < from && self.wait_until(from)? == Wake::Notified {
            stats.by_event += 1;
            return Ok(Wake::Notified);
        }
        let end = window.until_ns.min(deadline_ns);
        let spin_start = osl_rt::now_ns();
        let mut now = spin_start;
        while now < end {
            if ready() {
                stats.spin_ns += now - spin_start;
                stats.by_poll += 1;
                return Ok(Wake::Notified);
            }
            std::hint::spin_loop();
            now = osl_rt::now_ns();
        }
        stats.spin_ns += now.saturating_sub(spin_start);
        let w = self.wait_until(deadline_ns)?;
        match w {
            Wake::Notified => stats.by_event += 1,
            Wake::Deadline => stats.timed_out += 1,
        }
        Ok(w)
    }

    /// Number of publishers currently connected to the topic.
    pub fn publishers(&self) -> usize {
        self.factory.dynamic_config().number_of_publishers()
    }

    /// Connects to publishers that appeared since the last receive.
    pub fn update_connections(&self) {
        let _ = self.subscriber.update_connections();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use osl_msgs::SensorFrame;

    fn unique_prefix(tag: &str) -> String {
        format!("t{}{}", tag, std::process::id())
    }

    #[test]
    fn prefixes_are_checked() {
        assert!(matches!(stack_config(""), Err(IpcError::BadPrefix { .. })));
        assert!(matches!(
            stack_config("a/b"),
            Err(IpcError::BadPrefix { .. })
        ));
        assert!(matches!(
            stack_config(&"x".repeat(MAX_PREFIX_LEN + 1)),
            Err(IpcError::BadPrefix { .. })
        ));
        assert!(stack_config("osl_test-1").is_ok());
    }

    #[test]
    fn frames_flow_and_waits_respect_the_deadline() {
        let prefix = unique_prefix("flow");
        let a = Bus::open(&prefix, "pub").expect("bus a");
        let b = Bus::open(&prefix, "sub").expect("bus b");
        let p = a
            .publisher::<SensorFrame>(&topic::SENSOR_FRAME)
            .expect("publisher");
        let s = b
            .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
            .expect("subscriber");
        // Nothing sent: the wait ends at the deadline, not before.
        let start = osl_rt::now_ns();
        assert_eq!(
            s.wait_until(start + 5_000_000).expect("wait"),
            Wake::Deadline
        );
        assert!(osl_rt::now_ns() >= start + 5_000_000);
        p.update_connections();
        for seq in 0..3 {
            let f = SensorFrame {
                seq,
                ..Default::default()
            };
            assert_eq!(p.send(&f).expect("send"), 1);
        }
        assert_eq!(
            s.wait_until(osl_rt::now_ns() + 1_000_000_000)
                .expect("wait"),
            Wake::Notified
        );
        assert_eq!(s.try_recv().expect("recv").map(|f| f.seq), Some(0));
        let (last, n) = s.latest().expect("latest");
        assert_eq!((last.map(|f| f.seq), n), (Some(2), 2));
        assert_eq!(p.subscribers(), 1);
        assert_eq!(s.publishers(), 1);
        let others = a.other_alive_nodes();
        assert_eq!(others.len(), 1);
        assert_eq!(others[0].name, "sub");
    }

    /// A thread with its own node that sends one frame on `prefix`'s sensor topic at `at_ns`
    /// and keeps its publisher until the sender is told to go (a subscriber that has not
    /// connected yet would lose the sample of a publisher that is gone).
    struct SendAt {
        done: std::sync::mpsc::Sender<()>,
        thread: std::thread::JoinHandle<()>,
    }

    impl SendAt {
        fn new(prefix: &str, at_ns: u64) -> SendAt {
            let prefix = prefix.to_string();
            let (done, wait) = std::sync::mpsc::channel();
            let thread = std::thread::spawn(move || {
                let bus = Bus::open(&prefix, "late-pub").expect("bus");
                let p = bus
                    .publisher::<SensorFrame>(&topic::SENSOR_FRAME)
                    .expect("publisher");
                while p.subscribers() == 0 {
                    std::thread::sleep(Duration::from_millis(1));
                }
                p.update_connections();
                let now = osl_rt::now_ns();
                if at_ns > now {
                    std::thread::sleep(Duration::from_nanos(at_ns - now));
                }
                p.send(&SensorFrame::default()).expect("send");
                let _ = wait.recv();
            });
            SendAt { done, thread }
        }

        fn finish(self) {
            let _ = self.done.send(());
            self.thread.join().expect("sender");
        }
    }

    #[test]
    fn a_scheduled_wait_polls_in_its_window_and_falls_back_to_the_event() {
        let prefix = unique_prefix("sched");
        let b = Bus::open(&prefix, "sub").expect("bus");
        let s = b
            .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
            .expect("subscriber");
        let ms = 1_000_000u64;
        let mut st = WaitStats::default();

        // Due inside the window: found by polling, and the spin is bounded by the window.
        let t = osl_rt::now_ns();
        let tx = SendAt::new(&prefix, t + 50 * ms);
        let w = PollWindow {
            from_ns: t + 5 * ms,
            until_ns: t + 2_000 * ms,
        };
        let ready = || s.has_samples().expect("peek");
        assert_eq!(
            s.wait_scheduled(w, t + 3_000 * ms, ready, &mut st)
                .expect("wait"),
            Wake::Notified
        );

        assert_eq!((st.waits, st.by_poll, st.by_event), (1, 1, 0));
        assert!(st.spin_ns > 0 && st.spin_ns < 1_995 * ms, "{st:?}");
        assert!(s.try_recv().expect("recv").is_some());
        tx.finish();

        // Its notification is still pending: the next wait drains it and, with nothing sent,
        // ends at its deadline (an undrained one would end it at once).
        let t = osl_rt::now_ns();
        let w = PollWindow::around(t + 500 * ms, ms, ms);
        assert_eq!(
            s.wait_scheduled(w, t + 30 * ms, ready, &mut st)
                .expect("wait"),
            Wake::Deadline
        );
        assert!(osl_rt::now_ns() >= t + 30 * ms);
        assert_eq!((st.timed_out, st.by_event), (1, 0));

        // Early (before the window): the event wakes it, long before the window opens.
        let spun = st.spin_ns;
        let t = osl_rt::now_ns();
        let tx = SendAt::new(&prefix, t + 10 * ms);
        let w = PollWindow::around(t + 2_000 * ms, ms, ms);
        assert_eq!(
            s.wait_scheduled(w, t + 3_000 * ms, ready, &mut st)
                .expect("wait"),
            Wake::Notified
        );
        assert!(osl_rt::now_ns() < t + 1_999 * ms);

        assert_eq!((st.by_event, st.spin_ns), (1, spun));
        assert!(s.try_recv().expect("recv").is_some());
        tx.finish();

        // Late (after the window): the spin stops at the window's end, the event wakes it.
        let t = osl_rt::now_ns();
        let tx = SendAt::new(&prefix, t + 300 * ms);
        let w = PollWindow {
            from_ns: t + ms,
            until_ns: t + 3 * ms,
        };
        assert_eq!(
            s.wait_scheduled(w, t + 3_000 * ms, ready, &mut st)
                .expect("wait"),
            Wake::Notified
        );

        assert!(s.try_recv().expect("recv").is_some());
        tx.finish();
        assert_eq!((st.waits, st.by_poll, st.by_event), (4, 1, 2));
        assert!(st.spin_ns - spun < 250 * ms, "{st:?}");
    }

    #[test]
    fn the_next_frame_is_due_at_the_earliest_projection() {
        let ms = 1_000_000u64;
        let mut s = ArrivalSchedule::default();
        assert_eq!(s.next_due(10 * ms), None);
        // Frames 0..4 on a 10 ms grid starting at 1 s, sent 300, 50, 800, 120 µs late.
        for (seq, late_us) in [(0u64, 300u64), (1, 50), (2, 800), (3, 120)] {
            s.record(seq, 1_000 * ms + seq * 10 * ms + late_us * 1000);
        }
        // The last frame (120 µs late) says 1.040 120 s; frame 1 says 1.040 050 s.
        assert_eq!(s.next_due(10 * ms), Some(1_040 * ms + 50_000));
        // A skipped frame: seq 5 after 3 projects two periods on.
        s.record(5, 1_050 * ms + 400_000);
        assert_eq!(s.next_due(10 * ms), Some(1_060 * ms + 50_000));
        // Old frames leave the ring: after 16 more frames 200 µs late, that is the due time.
        for seq in 6..22 {
            s.record(seq, 1_000 * ms + seq * 10 * ms + 200_000);
        }
        assert_eq!(s.next_due(10 * ms), Some(1_220 * ms + 200_000));
        // hwio restarted: seq back to 0, the old grid is forgotten.
        s.record(0, 5_000 * ms + 7_000);
        assert_eq!(s.next_due(10 * ms), Some(5_010 * ms + 7_000));
    }

    #[test]
    fn stacks_with_different_prefixes_are_isolated() {
        let a = Bus::open(&unique_prefix("isoa"), "pub").expect("bus a");
        let b = Bus::open(&unique_prefix("isob"), "sub").expect("bus b");
        let p = a
            .publisher::<SensorFrame>(&topic::SENSOR_FRAME)
            .expect("publisher");
        let s = b
            .subscriber::<SensorFrame>(&topic::SENSOR_FRAME)
            .expect("subscriber");
        p.update_connections();
        assert_eq!(p.send(&SensorFrame::default()).expect("send"), 0);
        assert_eq!(s.try_recv().expect("recv"), None);
        assert!(a.other_alive_nodes().is_empty());
    }
}
