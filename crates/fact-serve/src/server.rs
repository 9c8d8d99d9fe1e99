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

use fact_policy::Policy;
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
        }
    }
}

/// Time allowed for a client's HTTP request head.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

struct Shared {
    policy: Policy,
    spec: ModelSpec,
    config: ServeConfig,
    metadata: Vec<u8>,
    active: AtomicUsize,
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
    pub fn bind(addr: &str, policy: Policy, config: ServeConfig) -> Result<Server, ServeError> {
        let spec = ModelSpec::of(policy.config());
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
        ));
        let listener =
            TcpListener::bind(addr).map_err(|e| ServeError::io(format!("binding {addr}"), e))?;
        Ok(Server {
            listener,
            shared: Arc::new(Shared {
                policy,
                spec,
                config,
                metadata,
                active: AtomicUsize::new(0),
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
            let id = shared.connections.fetch_add(1, Ordering::SeqCst);
            let spawned = std::thread::Builder::new()
                .name(format!("client-{id}"))
                .spawn(move || connection(stream, &shared, id));
            if let Err(e) = spawned {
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
    let peer = stream
        .peer_addr()
        .map(|a| a.to_string())
        .unwrap_or_else(|_| "?".into());
    let _ = stream.set_nodelay(true);
    let _ = stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT));
    match request_path(&stream) {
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
            if given != Some(format!("Api-Key {key}").as_str()) {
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
    let _slot = admitted.get().then(|| Slot(&shared.active));
    let mut ws = match accepted {
        Ok(ws) => ws,
        Err(e) => {
            tracing::info!("{peer}: handshake refused: {e}");
            return;
        }
    };
    let _ = ws.get_ref().set_read_timeout(None);
    tracing::debug!("{peer}: client {id} connected");
    match session(&mut ws, shared, id) {
        Ok(()) => tracing::debug!("{peer}: client {id} left"),
        Err(e) => {
            tracing::warn!("{peer}: client {id}: {e}");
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
    loop {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(());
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
        if let Some((index, &value)) = chunk.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ServeError::NonFinite { index, value });
        }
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
/// handshake reads it again).
fn request_path(stream: &TcpStream) -> Result<String, String> {
    let start = Instant::now();
    let mut buf = [0u8; 2048];
    loop {
        let n = stream.peek(&mut buf).map_err(|e| e.to_string())?;
        if n == 0 {
            return Err("closed before the request".into());
        }
        if let Some(end) = buf[..n].windows(2).position(|w| w == b"\r\n") {
            let line = String::from_utf8_lossy(&buf[..end]);
            let mut parts = line.split(' ');
            return match (parts.next(), parts.next()) {
                (Some(_method), Some(path)) => Ok(path.to_string()),
                _ => Err(format!("bad request line {line:?}")),
            };
        }
        if n == buf.len() {
            return Err("request line too long".into());
        }
        if start.elapsed() > HANDSHAKE_TIMEOUT {
            return Err("timed out reading the request line".into());
        }
        std::thread::sleep(Duration::from_millis(1));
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
