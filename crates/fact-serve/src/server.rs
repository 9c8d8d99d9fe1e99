//! The policy server: openpi's websocket protocol (as `openpi-client`'s
//! `WebsocketClientPolicy` speaks it: a metadata frame on connect, then msgpack-numpy requests
//! and replies; https://github.com/Physical-Intelligence/openpi), one thread per client.
//!
//! On connect the server sends the metadata frame; then each binary msgpack request gets one
//! binary msgpack reply. Any error (malformed msgpack, a wrong dtype, shape or key, a frame over
//! the limit) is sent as a text frame naming the key or the limit, and the connection is closed
//! with code 1011; other clients are not disturbed. `GET /healthz` answers `200 OK`. With an API
//! key, a handshake without `Authorization: Api-Key <key>` is refused with 401.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use fact_core::{ActionChunk, Observation};
use fact_policy::Policy;
use fact_policy::pi::PiPolicy;
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::http::StatusCode;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Message, WebSocket};

use crate::ServeError;
use crate::protocol::{self, ModelSpec, ObservationKeys, Session, Timing};
use crate::wire::{self, NdArray};

/// Server settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// Which request keys carry what.
    pub keys: ObservationKeys,
    /// Required API key (none: open).
    pub api_key: Option<String>,
    /// Largest request accepted (bytes).
    pub max_message_bytes: usize,
    /// Most clients served at once; more are refused with 503.
    pub max_clients: usize,
    /// Seed of the noise seeds of requests that bring none (connection `i` uses `seed + i`).
    pub seed: u64,
    /// The prompt of requests without one.
    pub prompt: Option<String>,
    /// A client that sends nothing (not even a pong to the server's pings) for this long is
    /// closed, freeing its slot; a live client idle between episodes answers the pings and
    /// stays. Pings go out after half of it without a message.
    pub idle_timeout: Duration,
    /// Most connections in their HTTP handshake at once; more are closed at once (a slow
    /// client holds a thread, not a client slot, while it handshakes).
    pub max_handshakes: usize,
    /// Time allowed for a client's whole HTTP request head, however slowly it arrives.
    pub handshake_timeout: Duration,
    /// What the actions' translation is relative to, as in the policy's training data. Told
    /// to clients in the metadata.
    pub action_frame: fact_core::ActionFrame,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            keys: ObservationKeys::default(),
            api_key: None,
            max_message_bytes: 16 << 20,
            max_clients: 32,
            seed: 0,
            prompt: None,
            idle_timeout: Duration::from_secs(60),
            max_handshakes: 64,
            handshake_timeout: Duration::from_secs(10),
            action_frame: fact_core::ActionFrame::Measured,
        }
    }
}

/// What the server serves: fact's own policies and the real pi0.5 / pi0 alike.
pub trait ServedPolicy: Send + Sync {
    /// The shapes a request must fit.
    fn spec(&self) -> ModelSpec;
    /// A handle for one client on the same weights, with its own per-episode state.
    fn fork(&self) -> Box<dyn ServedPolicy>;
    /// A new episode starts (forget the client's per-episode state).
    fn reset(&self);
    /// One action chunk for `obs`, the sampler's noise from `seed`.
    fn predict(&self, obs: &Observation, seed: u64) -> Result<ActionChunk, ServeError>;
}

impl ServedPolicy for Box<dyn ServedPolicy> {
    fn spec(&self) -> ModelSpec {
        (**self).spec()
    }
    fn fork(&self) -> Box<dyn ServedPolicy> {
        (**self).fork()
    }
    fn reset(&self) {
        (**self).reset();
    }
    fn predict(&self, obs: &Observation, seed: u64) -> Result<ActionChunk, ServeError> {
        (**self).predict(obs, seed)
    }
}

impl ServedPolicy for Policy {
    fn spec(&self) -> ModelSpec {
        ModelSpec::of(self.config())
    }
    fn fork(&self) -> Box<dyn ServedPolicy> {
        Box::new(Policy::fork(self))
    }
    fn reset(&self) {
        Policy::reset(self);
    }
    fn predict(&self, obs: &Observation, seed: u64) -> Result<ActionChunk, ServeError> {
        Ok(Policy::predict(self, obs, seed)?)
    }
}

impl ServedPolicy for PiPolicy {
    fn spec(&self) -> ModelSpec {
        let m = self.meta();
        ModelSpec {
            cameras: m.cameras.len(),
            image_size: self.config().vision.image,
            state_dim: m.state_dim,
            horizon: self.config().chunk,
            action_dim: m.action_dim,
            uses_force: m.force.enabled(),
            force: m.force.label(),
            actions: Some(format!(
                "the training dataset's `action` feature ({} values per step, in its units: \
                 LeRobot's post-processor applied)",
                m.action_dim
            )),
        }
    }
    fn fork(&self) -> Box<dyn ServedPolicy> {
        Box::new(self.clone())
    }
    fn reset(&self) {}
    fn predict(&self, obs: &Observation, seed: u64) -> Result<ActionChunk, ServeError> {
        Ok(PiPolicy::predict(self, obs, seed)?)
    }
}

/// Longest HTTP request head read.
const MAX_HEAD: usize = 16 << 10;

struct Shared {
    policy: Box<dyn ServedPolicy>,
    spec: ModelSpec,
    config: ServeConfig,
    metadata: Vec<u8>,
    active: AtomicUsize,
    /// Connections in their handshake now.
    handshaking: AtomicUsize,
    connections: AtomicU64,
    stop: AtomicBool,
}

/// A bound server, not yet serving.
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
}

/// A server running on its own thread (tests, benchmarks, `fact run`'s self-check).
pub struct ServerHandle {
    addr: SocketAddr,
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    /// Bind `addr` (e.g. `0.0.0.0:8000`, or port 0 for any free port) to serve `policy`.
    pub fn bind(
        addr: &str,
        policy: impl ServedPolicy + 'static,
        config: ServeConfig,
    ) -> Result<Server, ServeError> {
        let spec = policy.spec();
        config.keys.validate(spec.cameras)?;
        if config.max_message_bytes < 1024 {
            return Err(ServeError::Config {
                field: "max_message_bytes".into(),
                message: format!("{} is too small (at least 1024)", config.max_message_bytes),
            });
        }
        if config.max_clients == 0 {
            return Err(ServeError::Config {
                field: "max_clients".into(),
                message: "must be at least 1".into(),
            });
        }
        let metadata = wire::pack(&protocol::metadata(
            &spec,
            &config.keys,
            config.prompt.as_deref(),
            config.max_message_bytes,
            config.action_frame,
        ));
        let listener =
            TcpListener::bind(addr).map_err(|e| ServeError::io(format!("binding {addr}"), e))?;
        Ok(Server {
            listener,
            shared: Arc::new(Shared {
                policy: Box::new(policy),
                spec,
                config,
                metadata,
                active: AtomicUsize::new(0),
                handshaking: AtomicUsize::new(0),
                connections: AtomicU64::new(0),
                stop: AtomicBool::new(false),
            }),
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// Serve until the process ends (or [`ServerHandle::stop`]).
    pub fn serve(self) {
        for stream in self.listener.incoming() {
            if self.shared.stop.load(Ordering::SeqCst) {
                break;
            }
            let stream = match stream {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!("accept failed: {e}");
                    continue;
                }
            };
            let shared = self.shared.clone();
            // Counted here, before the thread starts, so a flood cannot outrun the bound.
            let n = shared.handshaking.fetch_add(1, Ordering::SeqCst);
            if n >= shared.config.max_handshakes {
                shared.handshaking.fetch_sub(1, Ordering::SeqCst);
                tracing::warn!(
                    "closed a connection: {n} others are in their handshake (the limit)"
                );
                drop(stream);
                continue;
            }
            let id = shared.connections.fetch_add(1, Ordering::SeqCst);
            let spawned = std::thread::Builder::new()
                .name(format!("client-{id}"))
                .spawn(move || connection(stream, &shared, id));
            if let Err(e) = spawned {
                self.shared.handshaking.fetch_sub(1, Ordering::SeqCst);
                tracing::error!("could not start a client thread: {e}");
            }
        }
    }

    /// Serve on a background thread.
    pub fn spawn(self) -> ServerHandle {
        let addr = self.local_addr();
        let shared = self.shared.clone();
        let thread = std::thread::spawn(move || self.serve());
        ServerHandle {
            addr,
            shared,
            thread: Some(thread),
        }
    }
}

impl ServerHandle {
    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://` address of the server.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// Clients connected now.
    pub fn active_clients(&self) -> usize {
        self.shared.active.load(Ordering::SeqCst)
    }

    /// Connections in their HTTP handshake now.
    pub fn handshaking(&self) -> usize {
        self.shared.handshaking.load(Ordering::SeqCst)
    }

    /// Stop accepting clients (connected clients finish their connection).
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect(self.addr);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Counts a client in and out.
struct Slot<'a>(&'a AtomicUsize);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn connection(stream: TcpStream, shared: &Shared, id: u64) {
    // Counted in by the accept loop; out when the handshake ends, however it ends.
    let handshake = Slot(&shared.handshaking);
    let peer = stream
        .peer_addr()
        .map(|a| a.to_string())
        .unwrap_or_else(|_| "?".into());
    let _ = stream.set_nodelay(true);
    let _ = stream.set_read_timeout(Some(shared.config.handshake_timeout));
    match request_path(&stream, shared.config.handshake_timeout) {
        Ok(path) if path == "/healthz" => {
            answer(stream, "200 OK", "OK\n");
            return;
        }
        Ok(_) => {}
        Err(e) => {
            tracing::debug!("{peer}: no HTTP request: {e}");
            return;
        }
    }
    let limit = shared.config.max_message_bytes;
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(limit))
        .max_frame_size(Some(limit));
    let api_key = shared.config.api_key.clone();
    // A client takes its slot only once its key is checked, so a refused handshake never
    // holds one (a client retrying at once with the right key is not turned away).
    let admitted = std::cell::Cell::new(false);
    let check = |req: &Request, resp: Response| -> Result<Response, ErrorResponse> {
        if let Some(key) = &api_key {
            let given = req
                .headers()
                .get("authorization")
                .and_then(|v| v.to_str().ok());
            let expected = format!("Api-Key {key}");
            if !given.is_some_and(|g| constant_time_eq(g.as_bytes(), expected.as_bytes())) {
                let why = if given.is_some() {
                    "invalid API key in the Authorization header"
                } else {
                    "missing API key: this server needs the header `Authorization: Api-Key <key>`"
                };
                let mut r = ErrorResponse::new(Some(why.to_string()));
                *r.status_mut() = StatusCode::UNAUTHORIZED;
                return Err(r);
            }
        }
        let n = shared.active.fetch_add(1, Ordering::SeqCst);
        if n >= shared.config.max_clients {
            shared.active.fetch_sub(1, Ordering::SeqCst);
            tracing::warn!("{peer}: refused, {n} clients already connected");
            let mut r = ErrorResponse::new(Some(format!(
                "the server is at its limit of {} clients\n",
                shared.config.max_clients
            )));
            *r.status_mut() = StatusCode::SERVICE_UNAVAILABLE;
            return Err(r);
        }
        admitted.set(true);
        Ok(resp)
    };
    let accepted = tungstenite::accept_hdr_with_config(stream, check, Some(ws_config));
    // The slot, if the callback took one, is given back when this function returns.
    let slot = admitted.get().then(|| Slot(&shared.active));
    let mut ws = match accepted {
        Ok(ws) => ws,
        Err(e) => {
            tracing::info!("{peer}: handshake refused: {e}");
            return;
        }
    };
    drop(handshake);
    // Reads wake every half idle timeout, to ping a quiet client or close a silent one; a
    // client that stops reading cannot hold a send for longer than the idle timeout.
    let half = (shared.config.idle_timeout / 2).max(Duration::from_millis(10));
    let _ = ws.get_ref().set_read_timeout(Some(half));
    let _ = ws.get_ref().set_write_timeout(Some(
        shared.config.idle_timeout.max(Duration::from_millis(10)),
    ));
    tracing::debug!("{peer}: client {id} connected");
    match session(&mut ws, shared, id) {
        Ok(()) => tracing::debug!("{peer}: client {id} left"),
        Err(e) => {
            tracing::warn!("{peer}: client {id}: {e}");
            // The slot is free while the closing handshake waits on the peer.
            drop(slot);
            close_with_error(&mut ws, &e.to_string());
        }
    }
}

/// Serve one client's requests until it leaves or errs.
fn session(ws: &mut WebSocket<TcpStream>, shared: &Shared, id: u64) -> Result<(), ServeError> {
    ws.send(Message::binary(shared.metadata.clone()))
        .map_err(|e| ServeError::ws("sending the metadata", e))?;
    let policy = shared.policy.fork();
    let mut session = Session::new(shared.config.seed.wrapping_add(id));
    let mut prev_total: Option<f64> = None;
    let cfg = &shared.config;
    let mut last_heard = Instant::now();
    loop {
        let msg = match ws.read() {
            Ok(m) => {
                last_heard = Instant::now();
                m
            }
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(());
            }
            // The read timeout: half the idle timeout without a whole message (a half-sent
            // frame counts as nothing).
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                if last_heard.elapsed() >= cfg.idle_timeout {
                    return Err(ServeError::Protocol(format!(
                        "no message for {:.1} s (the idle timeout): closed to free the slot",
                        last_heard.elapsed().as_secs_f64()
                    )));
                }
                // A live client answers with a pong, which counts as a message.
                ws.send(Message::Ping(Vec::new().into()))
                    .map_err(|e| ServeError::ws("pinging an idle client", e))?;
                continue;
            }
            Err(tungstenite::Error::Capacity(e)) => {
                return Err(match e {
                    tungstenite::error::CapacityError::MessageTooLong { size, max_size } => {
                        ServeError::Limit {
                            what: "a message".into(),
                            size,
                            limit: max_size,
                        }
                    }
                    other => ServeError::Protocol(other.to_string()),
                });
            }
            Err(tungstenite::Error::Protocol(e)) => {
                return Err(ServeError::Protocol(e.to_string()));
            }
            Err(e) => return Err(ServeError::ws("reading a request", e)),
        };
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                return Err(ServeError::Protocol(
                    "expected a binary msgpack frame, got a text frame".into(),
                ));
            }
            Message::Close(_) => return Ok(()),
            Message::Ping(_) => {
                // Send the queued pong now.
                let _ = ws.flush();
                continue;
            }
            Message::Pong(_) | Message::Frame(_) => continue,
        };
        let t0 = Instant::now();
        let value = wire::unpack(&bytes)?;
        let req = session.decode(&value, &cfg.keys, &shared.spec, cfg.prompt.as_deref())?;
        if req.reset {
            policy.reset();
        }
        let t1 = Instant::now();
        let chunk = policy.predict(&req.obs, req.seed)?;
        finite_actions(&chunk.data)?;
        let policy_ms = t1.elapsed().as_secs_f64() * 1e3;
        let actions = NdArray::from_f32(vec![chunk.horizon, chunk.action_dim], &chunk.data);
        let timing = Timing {
            policy_infer_ms: policy_ms,
            server_infer_ms: t0.elapsed().as_secs_f64() * 1e3,
            prev_total_ms: prev_total,
        };
        let out = wire::pack(&protocol::reply(&actions, &timing));
        ws.send(Message::binary(out))
            .map_err(|e| ServeError::ws("sending a reply", e))?;
        prev_total = Some(t0.elapsed().as_secs_f64() * 1e3);
    }
}

/// Whether two byte strings are equal, in time that depends on their lengths only (not on
/// where they first differ), so that an API key cannot be guessed byte by byte from response
/// times.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    // Keep the fold from being turned into an early-exit comparison.
    std::hint::black_box(diff) == 0
}

/// Refuse to send a chunk holding a non-finite action: its client gets the error frame. Loading
/// refuses non-finite weights and the decoder non-finite observations, so this guards what
/// the arithmetic itself might overflow to.
fn finite_actions(data: &[f32]) -> Result<(), ServeError> {
    match data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((index, &value)) => Err(ServeError::NonFinite { index, value }),
        None => Ok(()),
    }
}

/// openpi's error path: the error as a text frame, then close code 1011.
fn close_with_error(ws: &mut WebSocket<TcpStream>, message: &str) {
    let _ = ws.get_ref().set_read_timeout(Some(Duration::from_secs(2)));
    let _ = ws.send(Message::text(message.to_string()));
    // A close reason is limited to 123 bytes.
    let mut reason: String = "see the text frame for the error".into();
    if message.len() <= 120 {
        reason = message.to_string();
    }
    let _ = ws.close(Some(CloseFrame {
        code: CloseCode::Error,
        reason: reason.into(),
    }));
    // Finish the closing handshake (the peer answers the close frame), or give up after the
    // timeout.
    while ws.read().is_ok() {}
}

/// The path of the client's HTTP request line, read without consuming it (the websocket
/// handshake reads it again). Waits for the whole request head (up to [`MAX_HEAD`] bytes) within
/// `timeout` however slowly it arrives, so that the handshake that follows reads a
/// complete head and a client sending a byte every few seconds is cut off.
fn request_path(stream: &TcpStream, timeout: Duration) -> Result<String, String> {
    let start = Instant::now();
    let mut buf = vec![0u8; MAX_HEAD];
    loop {
        let left = timeout.saturating_sub(start.elapsed());
        if left.is_zero() {
            return Err("timed out reading the request head".into());
        }
        let _ = stream.set_read_timeout(Some(left));
        let n = stream.peek(&mut buf).map_err(|e| e.to_string())?;
        if n == 0 {
            return Err("closed before the request".into());
        }
        if buf[..n].windows(4).any(|w| w == b"\r\n\r\n") {
            let end = buf[..n].windows(2).position(|w| w == b"\r\n").unwrap_or(n);
            let line = String::from_utf8_lossy(&buf[..end]);
            let mut parts = line.split(' ');
            return match (parts.next(), parts.next()) {
                (Some(_method), Some(path)) => Ok(path.to_string()),
                _ => Err(format!("bad request line {line:?}")),
            };
        }
        if n == buf.len() {
            return Err(format!("request head over {MAX_HEAD} bytes"));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A plain HTTP answer, after reading the request head.
fn answer(mut stream: TcpStream, status: &str, body: &str) {
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") && head.len() < 16 << 10 {
        match stream.read(&mut byte) {
            Ok(1) => head.push(byte[0]),
            _ => break,
        }
    }
    let resp = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(resp.as_bytes());
    let _ = stream.flush();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_compare_equal_only_when_equal() {
        assert!(constant_time_eq(b"Api-Key s3cret", b"Api-Key s3cret"));
        assert!(!constant_time_eq(b"Api-Key s3cret", b"Api-Key s3creT"));
        assert!(!constant_time_eq(b"Api-Key s3cret", b"Api-Key s3cre"));
        assert!(!constant_time_eq(b"", b"x"));
        assert!(constant_time_eq(b"", b""));
    }

    #[test]
    fn a_non_finite_action_is_never_sent() {
        assert!(finite_actions(&[0.1, -2.0, 0.0]).is_ok());
        let e = finite_actions(&[0.1, f32::NAN, 1.0])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("value 1") && e.contains("NaN") && e.contains("not sent"),
            "{e}"
        );
        assert!(finite_actions(&[f32::INFINITY]).is_err());
    }
}
