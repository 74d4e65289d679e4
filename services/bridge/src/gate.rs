//! The gate: every client of the live view connects here, not to the Foxglove server, which
//! listens on an ephemeral loopback port behind it. The gate does the two things the server has
//! no hook for (docs/tools.md, "The live view"):
//!
//! - **a token**: when `[bridge] token_file` is set, the WebSocket upgrade must carry it
//!   (`ws://HOST:PORT/?token=…` or `Authorization: Bearer …`); a client without it gets HTTP 401
//!   and is logged with its address. The token is stripped before the request goes on.
//! - **its own bounded queue per client, with counts**: it reads the server's frames as fast as
//!   they come and queues them per client (`[bridge] backlog` messages, at most
//!   [`QUEUE_BYTES`]); when a client reads slower than the stack publishes, the oldest *data*
//!   message is dropped and counted. Control messages (advertisements, statuses, pings, close)
//!   are never dropped; a client so far behind that they pile up past the backlog is
//!   disconnected. The count reaches the client as a Foxglove status message, the bus as the
//!   bridge's `deadline_misses`, and the report per client.
//!
//! The server never sees a slow socket, so its own queue never fills and it never waits.

use std::collections::VecDeque;
use std::io::{self, BufRead, BufReader, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

/// Most bytes queued for one client; past it the oldest data messages go first.
pub const QUEUE_BYTES: usize = 16 << 20;
/// Largest WebSocket message the gate passes on (the recording's JSON is a few KiB).
const MAX_MESSAGE: u64 = 16 << 20;
/// A client whose socket takes nothing for this long is disconnected.
const STALLED_CLIENT: Duration = Duration::from_secs(30);
/// How long a client may take to send its upgrade request.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);
/// Largest upgrade request head.
const MAX_HEAD: usize = 8 << 10;
/// Kernel send buffer towards a client: small, so a stalled client shows as drops here rather
/// than as megabytes parked in the kernel.
const SEND_BUFFER: usize = 64 << 10;
/// How often a client's drop count is sent to it (when it changed).
const STATUS_EVERY: Duration = Duration::from_secs(1);
/// Connections kept in the report after they close.
const KEEP_CLOSED: usize = 64;

/// What the gate enforces.
#[derive(Debug, Clone)]
pub struct GateCfg {
    /// The token a client must present; `None`: any client on the listening address.
    pub token: Option<String>,
    /// Data messages queued per client before the oldest is dropped.
    pub backlog: usize,
    /// Clients served at once; one more gets HTTP 503.
    pub max_clients: usize,
}

/// One connection's counts, as the report shows them.
#[derive(Debug, Clone, Serialize)]
pub struct ClientCounts {
    /// The client's address.
    pub peer: String,
    /// Messages written to it.
    pub forwarded: u64,
    /// Data messages dropped because it read too slowly.
    pub dropped: u64,
    /// Most messages queued for it at once (never above the backlog).
    pub peak_queued: usize,
    /// Most bytes queued for it at once (never above [`QUEUE_BYTES`] plus one message).
    pub peak_queued_bytes: usize,
    /// Still connected.
    pub open: bool,
}

#[derive(Debug)]
struct ClientStats {
    peer: SocketAddr,
    forwarded: AtomicU64,
    dropped: AtomicU64,
    peak: AtomicUsize,
    peak_bytes: AtomicUsize,
    open: AtomicBool,
}

impl ClientStats {
    fn counts(&self) -> ClientCounts {
        ClientCounts {
            peer: self.peer.to_string(),
            forwarded: self.forwarded.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            peak_queued: self.peak.load(Ordering::Relaxed),
            peak_queued_bytes: self.peak_bytes.load(Ordering::Relaxed),
            open: self.open.load(Ordering::Relaxed),
        }
    }
}

#[derive(Debug, Default)]
struct Shared {
    clients: Mutex<Vec<Arc<ClientStats>>>,
    refused: AtomicU64,
    dropped_closed: AtomicU64,
}

/// The listening gate; connections run on threads of their own.
#[derive(Debug)]
pub struct Gate {
    local: SocketAddr,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
}

impl Gate {
    /// Serves `listener`, passing admitted clients to the server at `inner`.
    pub fn start(listener: TcpListener, inner: SocketAddr, cfg: GateCfg) -> io::Result<Gate> {
        let local = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let shared = Arc::new(Shared::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (sh, st) = (shared.clone(), stop.clone());
        let accept = std::thread::Builder::new()
            .name("gate-accept".into())
            .spawn(move || accept_loop(listener, inner, cfg, sh, st))?;
        Ok(Gate {
            local,
            shared,
            stop,
            accept: Some(accept),
        })
    }

    /// The address clients connect to (with the port the system gave for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Every connection's counts: the open ones and the last closed ones.
    pub fn clients(&self) -> Vec<ClientCounts> {
        lock(&self.shared.clients)
            .iter()
            .map(|c| c.counts())
            .collect()
    }

    /// Clients connected now.
    pub fn open_clients(&self) -> usize {
        lock(&self.shared.clients)
            .iter()
            .filter(|c| c.open.load(Ordering::Relaxed))
            .count()
    }

    /// Data messages dropped for slow clients since start, all connections together.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped_closed.load(Ordering::Relaxed)
            + lock(&self.shared.clients)
                .iter()
                .map(|c| c.dropped.load(Ordering::Relaxed))
                .sum::<u64>()
    }

    /// Connections refused (no or wrong token, too many clients, a bad request).
    pub fn refused(&self) -> u64 {
        self.shared.refused.load(Ordering::Relaxed)
    }

    /// Stops accepting; open connections end when the server behind stops.
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panicked connection thread leaves only counters behind: keep using them.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn accept_loop(
    listener: TcpListener,
    inner: SocketAddr,
    cfg: GateCfg,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
) {
    let cfg = Arc::new(cfg);
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((client, peer)) => {
                let (cfg, shared) = (cfg.clone(), shared.clone());
                let spawned = std::thread::Builder::new()
                    .name("gate-client".into())
                    .spawn(move || {
                        if let Err(e) = admit(client, peer, inner, &cfg, &shared) {
                            tracing::info!(%peer, "live-view client: {e}");
                        }
                    });
                if let Err(e) = spawned {
                    tracing::warn!(%peer, "no thread for a live-view client: {e}");
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                tracing::warn!("accepting a live-view client: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

/// The upgrade request's head, and the token it presents if any.
#[derive(Debug, PartialEq)]
struct Upgrade {
    /// The head to pass on: the token removed from the query and the headers.
    forward: String,
    /// The token from `?token=` or `Authorization: Bearer`.
    token: Option<String>,
}

/// Parses an HTTP upgrade request head (through its blank line).
fn parse_upgrade(head: &str) -> Result<Upgrade, &'static str> {
    let mut lines = head.split("\r\n");
    let request = lines.next().ok_or("an empty request")?;
    let mut parts = request.split(' ');
    let (Some(method), Some(target), Some(version)) = (parts.next(), parts.next(), parts.next())
    else {
        return Err("not an HTTP request");
    };
    if method != "GET" || !version.starts_with("HTTP/1.") {
        return Err("not a WebSocket upgrade (GET … HTTP/1.1)");
    }
    let (path, query) = target.split_once('?').unwrap_or((target, ""));
    let mut token = None;
    let kept: Vec<&str> = query
        .split('&')
        .filter(|kv| match kv.strip_prefix("token=") {
            Some(t) => {
                token = Some(t.to_string());
                false
            }
            None => !kv.is_empty(),
        })
        .collect();
    let target = if kept.is_empty() {
        path.to_string()
    } else {
        format!("{path}?{}", kept.join("&"))
    };
    let mut forward = format!("{method} {target} {version}\r\n");
    for line in lines {
        if line.is_empty() {
            continue;
        }
        if let Some((name, value)) = line.split_once(':')
            && name.trim().eq_ignore_ascii_case("authorization")
        {
            if let Some(t) = value.trim().strip_prefix("Bearer ") {
                token = Some(t.trim().to_string());
            }
            continue;
        }
        forward.push_str(line);
        forward.push_str("\r\n");
    }
    forward.push_str("\r\n");
    Ok(Upgrade { forward, token })
}

/// Equal without an early exit, so the time taken tells nothing about the token.
fn same_token(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

fn refuse(mut client: TcpStream, status: &str, why: &str) {
    let body = format!("osl-bridge: {why}\n");
    let _ = write!(
        client,
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: \
         close\r\n\r\n{body}",
        body.len()
    );
    let _ = client.shutdown(Shutdown::Both);
}

fn read_head(client: &mut TcpStream) -> io::Result<String> {
    client.set_read_timeout(Some(HANDSHAKE_TIMEOUT))?;
    let mut head = Vec::with_capacity(1024);
    let mut byte = [0u8; 1];
    // Byte by byte: nothing after the head may be consumed here (the client may pipeline).
    while !head.ends_with(b"\r\n\r\n") {
        if head.len() >= MAX_HEAD {
            return Err(io::Error::other("request head too long"));
        }
        if client.read(&mut byte)? == 0 {
            return Err(io::Error::other("closed before its request ended"));
        }
        head.push(byte[0]);
    }
    client.set_read_timeout(None)?;
    String::from_utf8(head).map_err(|_| io::Error::other("request head not UTF-8"))
}

/// One connection: the upgrade checked, then three threads (client → server bytes, server →
/// queue, queue → client) until either side closes.
fn admit(
    mut client: TcpStream,
    peer: SocketAddr,
    inner: SocketAddr,
    cfg: &GateCfg,
    shared: &Arc<Shared>,
) -> io::Result<()> {
    client.set_nonblocking(false)?;
    let head = match read_head(&mut client) {
        Ok(h) => h,
        Err(e) => {
            shared.refused.fetch_add(1, Ordering::Relaxed);
            refuse(client, "400 Bad Request", &e.to_string());
            return Err(e);
        }
    };
    let up = match parse_upgrade(&head) {
        Ok(u) => u,
        Err(why) => {
            shared.refused.fetch_add(1, Ordering::Relaxed);
            refuse(client, "400 Bad Request", why);
            return Err(io::Error::other(why));
        }
    };
    if let Some(want) = &cfg.token
        && !up.token.as_deref().is_some_and(|t| same_token(t, want))
    {
        shared.refused.fetch_add(1, Ordering::Relaxed);
        let why = if up.token.is_some() {
            "wrong token"
        } else {
            "no token"
        };
        tracing::warn!(%peer, "live-view client refused: {why}");
        refuse(client, "401 Unauthorized", "this live view needs its token");
        return Ok(());
    }
    let stats = {
        let mut all = lock(&shared.clients);
        let open = all
            .iter()
            .filter(|c| c.open.load(Ordering::Relaxed))
            .count();
        if open >= cfg.max_clients {
            drop(all);
            shared.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%peer, open, "live-view client refused: [bridge] max_clients reached");
            refuse(
                client,
                "503 Service Unavailable",
                "too many live-view clients",
            );
            return Ok(());
        }
        if all.len() >= KEEP_CLOSED + cfg.max_clients
            && let Some(i) = all.iter().position(|c| !c.open.load(Ordering::Relaxed))
        {
            let gone = all.remove(i);
            shared
                .dropped_closed
                .fetch_add(gone.dropped.load(Ordering::Relaxed), Ordering::Relaxed);
        }
        let s = Arc::new(ClientStats {
            peer,
            forwarded: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            peak: AtomicUsize::new(0),
            peak_bytes: AtomicUsize::new(0),
            open: AtomicBool::new(true),
        });
        all.push(s.clone());
        s
    };
    let result = relay(client, &up.forward, inner, cfg.backlog, &stats);
    stats.open.store(false, Ordering::Relaxed);
    let c = stats.counts();
    tracing::info!(
        %peer,
        forwarded = c.forwarded,
        dropped = c.dropped,
        peak_queued = c.peak_queued,
        "live-view client left"
    );
    result
}

fn relay(
    client: TcpStream,
    head: &str,
    inner: SocketAddr,
    backlog: usize,
    stats: &Arc<ClientStats>,
) -> io::Result<()> {
    let mut server = TcpStream::connect_timeout(&inner, Duration::from_secs(2))?;
    server.set_nodelay(true)?;
    client.set_nodelay(true)?;
    socket2::SockRef::from(&client).set_send_buffer_size(SEND_BUFFER)?;
    client.set_write_timeout(Some(STALLED_CLIENT))?;
    server.write_all(head.as_bytes())?;

    let queue = Arc::new(Queue::new(backlog, stats.clone()));
    let (mut c_read, mut s_write) = (client.try_clone()?, server.try_clone()?);
    let (c_close, s_close) = (client.try_clone()?, server.try_clone()?);
    let upstream = std::thread::Builder::new()
        .name("gate-up".into())
        .spawn(move || {
            // Client → server, byte for byte (the server refuses what it does not allow).
            let _ = io::copy(&mut c_read, &mut s_write);
            let _ = s_write.shutdown(Shutdown::Both);
        })?;
    let (q, st) = (queue.clone(), stats.clone());
    let writer = std::thread::Builder::new()
        .name("gate-down".into())
        .spawn(move || {
            write_queue(client, &q, &st);
            // The client is gone or stalled: end the server's side too.
            let _ = s_close.shutdown(Shutdown::Both);
        })?;
    let read = read_server(BufReader::new(server), &queue);
    queue.close();
    let _ = writer.join();
    let _ = c_close.shutdown(Shutdown::Both);
    let _ = upstream.join();
    read
}

/// Messages waiting for one client.
struct Queue {
    state: Mutex<QueueState>,
    ready: Condvar,
    backlog: usize,
    stats: Arc<ClientStats>,
}

#[derive(Default)]
struct QueueState {
    /// (droppable, the message's frames as they came).
    items: VecDeque<(bool, Vec<u8>)>,
    bytes: usize,
    control: usize,
    closed: bool,
}

impl Queue {
    fn new(backlog: usize, stats: Arc<ClientStats>) -> Queue {
        Queue {
            state: Mutex::new(QueueState::default()),
            ready: Condvar::new(),
            backlog,
            stats,
        }
    }

    /// Queues one message; false when the client is gone or too far behind on control messages.
    fn push(&self, droppable: bool, msg: Vec<u8>) -> bool {
        let mut s = lock(&self.state);
        if s.closed {
            return false;
        }
        if !droppable {
            if s.control >= self.backlog {
                s.closed = true;
                self.ready.notify_all();
                return false;
            }
            s.control += 1;
        }
        s.bytes += msg.len();
        s.items.push_back((droppable, msg));
        while s.items.len() > self.backlog || s.bytes > QUEUE_BYTES {
            let Some(i) = s.items.iter().position(|(d, _)| *d) else {
                break;
            };
            let (_, gone) = s.items.remove(i).expect("position is in range");
            s.bytes -= gone.len();
            self.stats.dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.stats.peak.fetch_max(s.items.len(), Ordering::Relaxed);
        self.stats.peak_bytes.fetch_max(s.bytes, Ordering::Relaxed);
        self.ready.notify_one();
        true
    }

    /// The next message, waiting at most `timeout`; `Err` once closed and empty.
    fn pop(&self, timeout: Duration) -> Result<Option<Vec<u8>>, ()> {
        let mut s = lock(&self.state);
        if s.items.is_empty() && !s.closed {
            s = self
                .ready
                .wait_timeout(s, timeout)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        match s.items.pop_front() {
            Some((droppable, m)) => {
                s.bytes -= m.len();
                if !droppable {
                    s.control -= 1;
                }
                Ok(Some(m))
            }
            None if s.closed => Err(()),
            None => Ok(None),
        }
    }

    fn close(&self) {
        lock(&self.state).closed = true;
        self.ready.notify_all();
    }
}

/// Reads the server's side: the upgrade response, then WebSocket frames, queued per message.
fn read_server(mut r: BufReader<TcpStream>, q: &Queue) -> io::Result<()> {
    let mut head = Vec::new();
    while !head.ends_with(b"\r\n\r\n") {
        if r.read_until(b'\n', &mut head)? == 0 {
            return Err(io::Error::other("the server closed during the upgrade"));
        }
    }
    let upgraded = head.starts_with(b"HTTP/1.1 101");
    if !q.push(false, head) || !upgraded {
        return Ok(());
    }
    let mut msg: Vec<u8> = Vec::new();
    let mut droppable = false;
    loop {
        let mut frame = Vec::new();
        let Some(f) = read_frame(&mut r, &mut frame)? else {
            return Ok(());
        };
        if f.opcode >= 8 {
            // Ping, pong, close: on their own, even between the frames of a message.
            if !q.push(false, frame) {
                return Ok(());
            }
            continue;
        }
        if f.opcode != 0 {
            msg.clear();
            // Foxglove's binary opcode 1 is message data, the only kind a slow client may lose.
            droppable = f.opcode == 2 && frame.get(f.header_len) == Some(&1);
        }
        msg.extend_from_slice(&frame);
        if f.fin && !q.push(droppable, std::mem::take(&mut msg)) {
            return Ok(());
        }
    }
}

/// What [`read_frame`] found.
#[derive(Debug, PartialEq)]
struct FrameHead {
    fin: bool,
    opcode: u8,
    header_len: usize,
}

/// One WebSocket frame (RFC 6455 §5.2), header and payload, appended to `out` as it came;
/// `None` at a clean end of stream.
fn read_frame(r: &mut impl Read, out: &mut Vec<u8>) -> io::Result<Option<FrameHead>> {
    let mut h = [0u8; 2];
    match r.read_exact(&mut h) {
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        r => r?,
    }
    out.extend_from_slice(&h);
    let len = match h[1] & 0x7f {
        126 => {
            let mut b = [0u8; 2];
            r.read_exact(&mut b)?;
            out.extend_from_slice(&b);
            u64::from(u16::from_be_bytes(b))
        }
        127 => {
            let mut b = [0u8; 8];
            r.read_exact(&mut b)?;
            out.extend_from_slice(&b);
            u64::from_be_bytes(b)
        }
        n => u64::from(n),
    };
    if h[1] & 0x80 != 0 {
        let mut m = [0u8; 4];
        r.read_exact(&mut m)?;
        out.extend_from_slice(&m);
    }
    if len > MAX_MESSAGE {
        return Err(io::Error::other(format!(
            "a {len}-byte frame from the server"
        )));
    }
    let header_len = out.len();
    out.resize(header_len + len as usize, 0);
    r.read_exact(&mut out[header_len..])?;
    Ok(Some(FrameHead {
        fin: h[0] & 0x80 != 0,
        opcode: h[0] & 0x0f,
        header_len,
    }))
}

/// A server-to-client text frame (unmasked).
fn text_frame(text: &str) -> Vec<u8> {
    let n = text.len();
    let mut f = vec![0x81];
    if n < 126 {
        f.push(n as u8);
    } else if n <= u16::MAX as usize {
        f.push(126);
        f.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        f.push(127);
        f.extend_from_slice(&(n as u64).to_be_bytes());
    }
    f.extend_from_slice(text.as_bytes());
    f
}

/// The Foxglove status a client sees when it has lost messages.
fn drop_status(dropped: u64) -> Vec<u8> {
    let msg = serde_json::json!({
        "op": "status",
        "level": 1,
        "id": "osl-bridge/dropped",
        "message": format!(
            "osl-bridge: {dropped} messages dropped for this connection: it reads slower \
             than the stack publishes (the leg is not affected)"
        ),
    });
    text_frame(&msg.to_string())
}

fn write_queue(mut client: TcpStream, q: &Queue, stats: &ClientStats) {
    let mut told = 0u64;
    let mut last_status = Instant::now();
    // The status goes in only between whole messages, and only once the upgrade is through.
    let mut upgraded = false;
    loop {
        let m = match q.pop(STATUS_EVERY) {
            Ok(m) => m,
            Err(()) => return,
        };
        if let Some(m) = m {
            if client.write_all(&m).is_err() {
                q.close();
                return;
            }
            upgraded = true;
            stats.forwarded.fetch_add(1, Ordering::Relaxed);
        }
        let dropped = stats.dropped.load(Ordering::Relaxed);
        if upgraded && dropped != told && last_status.elapsed() >= STATUS_EVERY {
            if client.write_all(&drop_status(dropped)).is_err() {
                q.close();
                return;
            }
            told = dropped;
            last_status = Instant::now();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEAD: &str = "GET /?token=abc123&x=1 HTTP/1.1\r\nHost: leg:8765\r\nUpgrade: \
                        websocket\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n";

    #[test]
    fn the_token_is_taken_from_the_query_or_the_header_and_not_passed_on() {
        let up = parse_upgrade(HEAD).expect("parses");
        assert_eq!(up.token.as_deref(), Some("abc123"));
        assert!(
            up.forward.starts_with("GET /?x=1 HTTP/1.1\r\n"),
            "{}",
            up.forward
        );
        assert!(!up.forward.contains("abc123"));
        assert!(
            up.forward
                .contains("Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n")
        );
        assert!(up.forward.ends_with("\r\n\r\n"));

        let bearer = "GET / HTTP/1.1\r\nauthorization: Bearer s3cret\r\nHost: x\r\n\r\n";
        let up = parse_upgrade(bearer).expect("parses");
        assert_eq!(up.token.as_deref(), Some("s3cret"));
        assert_eq!(up.forward, "GET / HTTP/1.1\r\nHost: x\r\n\r\n");

        let none = parse_upgrade("GET / HTTP/1.1\r\nHost: x\r\n\r\n").expect("parses");
        assert_eq!(none.token, None);
        assert!(parse_upgrade("POST / HTTP/1.1\r\n\r\n").is_err());
        assert!(parse_upgrade("garbage\r\n\r\n").is_err());
    }

    #[test]
    fn tokens_match_only_when_equal() {
        assert!(same_token("abcdef", "abcdef"));
        assert!(!same_token("abcdef", "abcdeg"));
        assert!(!same_token("abcdef", "abcde"));
        assert!(!same_token("", "a"));
    }

    #[test]
    fn frames_of_every_length_class_read_back_as_written() {
        for n in [0usize, 5, 125, 126, 300, 65_535, 70_000] {
            let f = text_frame(&"x".repeat(n));
            let mut out = Vec::new();
            let h = read_frame(&mut &f[..], &mut out)
                .expect("reads")
                .expect("a frame");
            assert_eq!(out, f, "{n}");
            assert!(h.fin && h.opcode == 1, "{h:?}");
            assert_eq!(out.len() - h.header_len, n);
        }
        assert!(
            read_frame(&mut &[][..], &mut Vec::new())
                .expect("eof")
                .is_none()
        );
        // A cut frame is an error, not a clean end.
        let f = text_frame("hello");
        assert!(read_frame(&mut &f[..4], &mut Vec::new()).is_err());
    }

    fn stats() -> Arc<ClientStats> {
        Arc::new(ClientStats {
            peer: "127.0.0.1:1".parse().expect("addr"),
            forwarded: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            peak: AtomicUsize::new(0),
            peak_bytes: AtomicUsize::new(0),
            open: AtomicBool::new(true),
        })
    }

    #[test]
    fn a_full_queue_drops_the_oldest_data_and_never_a_control_message() {
        let st = stats();
        let q = Queue::new(16, st.clone());
        assert!(q.push(false, b"advertise".to_vec()));
        for i in 0..100u8 {
            assert!(q.push(true, vec![i]));
        }
        assert_eq!(st.dropped.load(Ordering::Relaxed), 85);
        assert_eq!(st.peak.load(Ordering::Relaxed), 16);
        // The control message first, then the newest 15 data messages in order.
        let mut got = Vec::new();
        while let Ok(Some(m)) = q.pop(Duration::ZERO) {
            got.push(m);
        }
        assert_eq!(got[0], b"advertise");
        assert_eq!(
            got[1..],
            (85..100u8).map(|i| vec![i]).collect::<Vec<_>>()[..]
        );
        // Control messages piling up past the backlog end the connection instead.
        let q = Queue::new(16, stats());
        assert!((0..16).all(|_| q.push(false, vec![0])));
        assert!(!q.push(false, vec![0]));
        q.close();
        assert!(q.pop(Duration::ZERO).is_ok(), "queued messages still drain");
    }

    #[test]
    fn the_byte_bound_holds_for_large_messages() {
        let st = stats();
        let q = Queue::new(1024, st.clone());
        for _ in 0..40 {
            assert!(q.push(true, vec![0; 1 << 20]));
        }
        assert!(st.peak_bytes.load(Ordering::Relaxed) <= QUEUE_BYTES + (1 << 20));
        assert_eq!(st.dropped.load(Ordering::Relaxed), 40 - 16);
    }
}
