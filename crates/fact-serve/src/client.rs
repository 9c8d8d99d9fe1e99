//! A client of a policy server (fact's or any openpi-protocol server that takes fact's keys):
//! connects, reads the metadata, and implements [`Actor`], so a simulated rollout or the
//! real-time runner drives a remote policy exactly as an in-process one.
//!
//! It sends only the F/T windows the server has not seen: it compares each observation's
//! history with the previous one's and sends the windows since (all of them, with the history,
//! when the two do not line up).

use std::net::TcpStream;
use std::time::Duration;

use fact_core::{
    ActionChunk, Actor, ActorError, ForceWindow, HISTORY_LEN, Observation, WINDOW_LEN, WRENCH_DIM,
};
use rmpv::Value;
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::ServeError;
use crate::protocol::{ObservationKeys, Timing};
use crate::wire::{self, NdArray, get, map};

/// What the server said about itself on connect.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerInfo {
    /// Its observation keys.
    pub keys: ObservationKeys,
    /// Actions per chunk.
    pub horizon: usize,
    /// Values per action.
    pub action_dim: usize,
}

impl ServerInfo {
    /// Read fact's metadata frame; a server that sends other metadata (openpi's `{}`) gets the
    /// default keys, with horizon and dimension learnt from the first reply.
    pub fn from_metadata(meta: &Value) -> ServerInfo {
        let Value::Map(m) = meta else {
            return ServerInfo::unknown();
        };
        let size = |k: &str| get(m, k).and_then(Value::as_u64).unwrap_or(0) as usize;
        let mut keys = ObservationKeys::default();
        if let Some(Value::Map(k)) = get(m, "keys") {
            let text = |name: &str, into: &mut String| {
                if let Some(s) = get(k, name).and_then(Value::as_str) {
                    *into = s.to_string();
                }
            };
            text("state", &mut keys.state);
            text("wrench", &mut keys.wrench);
            text("history", &mut keys.history);
            text("prompt", &mut keys.prompt);
            text("reset", &mut keys.reset);
            text("noise_seed", &mut keys.noise_seed);
            if let Some(Value::Array(imgs)) = get(k, "images") {
                keys.images = imgs
                    .iter()
                    .filter_map(|v| v.as_str().map(String::from))
                    .collect();
            }
        }
        ServerInfo {
            keys,
            horizon: size("action_horizon"),
            action_dim: size("action_dim"),
        }
    }

    fn unknown() -> ServerInfo {
        ServerInfo {
            keys: ObservationKeys::default(),
            horizon: 0,
            action_dim: 0,
        }
    }
}

/// A connection to a policy server.
pub struct Client {
    ws: WebSocket<TcpStream>,
    metadata: Value,
    info: ServerInfo,
    /// History and current window of the previous request in this episode.
    last: Option<(Vec<ForceWindow>, ForceWindow)>,
    timing: Option<Timing>,
}

impl Client {
    /// Connect to `url` (`ws://host:port`), with an API key if the server wants one, and read
    /// its metadata.
    pub fn connect(url: &str, api_key: Option<&str>) -> Result<Client, ServeError> {
        let mut req = url
            .into_client_request()
            .map_err(|e| ServeError::ws(format!("server address {url:?}"), e))?;
        if let Some(k) = api_key {
            let v =
                HeaderValue::from_str(&format!("Api-Key {k}")).map_err(|_| ServeError::Config {
                    field: "api_key".into(),
                    message: "not a valid HTTP header value".into(),
                })?;
            req.headers_mut().insert("authorization", v);
        }
        let host = req.uri().host().unwrap_or("localhost").to_string();
        let port = req.uri().port_u16().unwrap_or(80);
        let stream = TcpStream::connect((host.as_str(), port))
            .map_err(|e| ServeError::io(format!("connecting to {url}"), e))?;
        let _ = stream.set_nodelay(true);
        // No limit on what the server sends (openpi's client sets max_size=None too).
        let cfg = WebSocketConfig::default()
            .max_message_size(None)
            .max_frame_size(None);
        let (mut ws, _) =
            tungstenite::client::client_with_config(req, stream, Some(cfg)).map_err(|e| {
                let why = match e {
                    tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r)) => {
                        let body = r
                            .body()
                            .as_ref()
                            .map(|b| String::from_utf8_lossy(b).into_owned())
                            .unwrap_or_default();
                        format!("HTTP {}: {}", r.status(), body.trim())
                    }
                    other => other.to_string(),
                };
                ServeError::Protocol(format!("handshake with {url}: {why}"))
            })?;
        let metadata = match read(&mut ws)? {
            Reply::Binary(b) => wire::unpack(&b)?,
            Reply::Text(t) => return Err(ServeError::Server(t)),
        };
        let info = ServerInfo::from_metadata(&metadata);
        Ok(Client {
            ws,
            metadata,
            info,
            last: None,
            timing: None,
        })
    }

    /// The server's metadata frame.
    pub fn metadata(&self) -> &Value {
        &self.metadata
    }

    /// What the metadata said.
    pub fn info(&self) -> &ServerInfo {
        &self.info
    }

    /// The timing the server reported for the last reply.
    pub fn last_timing(&self) -> Option<Timing> {
        self.timing
    }

    /// Give up waiting for a reply after `timeout` (none: wait forever).
    pub fn set_timeout(&mut self, timeout: Option<Duration>) -> Result<(), ServeError> {
        self.ws
            .get_ref()
            .set_read_timeout(timeout)
            .map_err(|e| ServeError::io("setting the read timeout", e))
    }

    /// Send any request map, get the reply map (errors from the server come back as
    /// [`ServeError::Server`]).
    pub fn request(&mut self, obs: &Value) -> Result<Value, ServeError> {
        self.ws
            .send(Message::binary(wire::pack(obs)))
            .map_err(|e| ServeError::ws("sending a request", e))?;
        match read(&mut self.ws)? {
            Reply::Binary(b) => wire::unpack(&b),
            Reply::Text(t) => Err(ServeError::Server(t)),
        }
    }

    /// One action chunk for `obs`; `seed` (when given) is the server's sampler seed.
    pub fn infer(
        &mut self,
        obs: &Observation,
        seed: Option<u64>,
    ) -> Result<ActionChunk, ServeError> {
        let keys = &self.info.keys;
        let mut entries: Vec<(&str, Value)> = Vec::new();
        if obs.images.len() != keys.images.len() {
            return Err(ServeError::key(
                keys.images.first().map_or("images", |s| s.as_str()),
                format!(
                    "the server takes {} images, the observation has {}",
                    keys.images.len(),
                    obs.images.len()
                ),
            ));
        }
        for (k, img) in keys.images.iter().zip(&obs.images) {
            let a = NdArray {
                dtype: wire::DType::parse("|u1").expect("a valid dtype"),
                shape: vec![img.height, img.width, 3],
                data: img.rgb.clone(),
            };
            entries.push((k.as_str(), a.to_value()));
        }
        entries.push((
            keys.state.as_str(),
            NdArray::from_f32(vec![obs.state.len()], &obs.state).to_value(),
        ));
        let reset = self.last.is_none();
        let new = if reset {
            obs.history
                .iter()
                .all(|w| *w == obs.wrench)
                .then_some(Vec::new())
        } else {
            self.last.as_ref().and_then(|(h, c)| new_windows(h, c, obs))
        };
        match new {
            Some(mut windows) => {
                windows.push(&obs.wrench);
                entries.push((keys.wrench.as_str(), windows_value(&windows)));
            }
            None => {
                entries.push((keys.wrench.as_str(), windows_value(&[&obs.wrench])));
                let h: Vec<&ForceWindow> = obs.history.iter().collect();
                if h.len() == HISTORY_LEN {
                    let mut v = windows_value(&h);
                    if let Value::Map(m) = &mut v {
                        // (30, 27, 6) even for one window.
                        set_shape(m, vec![HISTORY_LEN, WINDOW_LEN, WRENCH_DIM]);
                    }
                    entries.push((keys.history.as_str(), v));
                }
            }
        }
        entries.push((keys.prompt.as_str(), Value::from(obs.instruction.as_str())));
        entries.push((keys.reset.as_str(), Value::Boolean(reset)));
        if let Some(s) = seed {
            entries.push((keys.noise_seed.as_str(), Value::from(s)));
        }
        let reply = self.request(&map(entries))?;
        self.last = Some((obs.history.clone(), obs.wrench.clone()));
        let (chunk, timing) = parse_reply(&reply)?;
        self.timing = Some(timing);
        Ok(chunk)
    }

    /// Start a new episode: the next request carries `reset`.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Close the connection politely.
    pub fn close(mut self) {
        let _ = self.ws.close(None);
        while self.ws.read().is_ok() {}
    }
}

impl Actor for Client {
    fn reset(&mut self) -> Result<(), ActorError> {
        Client::reset(self);
        Ok(())
    }

    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, ActorError> {
        self.infer(obs, Some(seed))
            .map_err(|e| ActorError(e.to_string()))
    }
}

/// The windows that entered the history since the previous request (without the current one),
/// or none when the histories do not line up.
fn new_windows<'a>(
    prev_history: &[ForceWindow],
    prev_current: &ForceWindow,
    obs: &'a Observation,
) -> Option<Vec<&'a ForceWindow>> {
    let h = &obs.history;
    let len = h.len();
    if len != prev_history.len() || len == 0 {
        return None;
    }
    (1..=len).find_map(|n| {
        let lines_up = h[len - n] == *prev_current && h[..len - n] == prev_history[n..];
        lines_up.then(|| h[len - n + 1..].iter().collect())
    })
}

fn windows_value(windows: &[&ForceWindow]) -> Value {
    let values: Vec<f32> = windows.iter().flat_map(|w| w.0.iter().copied()).collect();
    let shape = if windows.len() == 1 {
        vec![WINDOW_LEN, WRENCH_DIM]
    } else {
        vec![windows.len(), WINDOW_LEN, WRENCH_DIM]
    };
    NdArray::from_f32(shape, &values).to_value()
}

fn set_shape(m: &mut [(Value, Value)], shape: Vec<usize>) {
    for (k, v) in m.iter_mut() {
        if wire::key_text(k) == "shape" {
            *v = Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect());
        }
    }
}

/// Actions and timing from a reply map.
pub fn parse_reply(reply: &Value) -> Result<(ActionChunk, Timing), ServeError> {
    let Value::Map(m) = reply else {
        return Err(ServeError::Protocol("the reply is not a map".into()));
    };
    let actions = get(m, "actions")
        .and_then(NdArray::from_value)
        .ok_or_else(|| ServeError::Protocol("the reply has no actions array".into()))?
        .map_err(|e| ServeError::Protocol(format!("actions: {e}")))?;
    let [horizon, dim] = actions.shape[..] else {
        return Err(ServeError::Protocol(format!(
            "actions of shape {:?}, expected (horizon, action_dim)",
            actions.shape
        )));
    };
    let data = actions
        .to_f32()
        .map_err(|e| ServeError::Protocol(format!("actions: {e}")))?;
    let ms = |outer: &str, inner: &str| -> Option<f64> {
        match get(m, outer)? {
            Value::Map(t) => get(t, inner).and_then(|v| wire::scalar(v).ok()),
            _ => None,
        }
    };
    let timing = Timing {
        policy_infer_ms: ms("policy_timing", "infer_ms").unwrap_or(0.0),
        server_infer_ms: ms("server_timing", "infer_ms").unwrap_or(0.0),
        prev_total_ms: ms("server_timing", "prev_total_ms"),
    };
    let chunk =
        ActionChunk::new(horizon, dim, data).map_err(|e| ServeError::Protocol(e.to_string()))?;
    Ok((chunk, timing))
}

enum Reply {
    Binary(Vec<u8>),
    Text(String),
}

fn read(ws: &mut WebSocket<TcpStream>) -> Result<Reply, ServeError> {
    loop {
        match ws.read() {
            Ok(Message::Binary(b)) => return Ok(Reply::Binary(b.to_vec())),
            Ok(Message::Text(t)) => return Ok(Reply::Text(t.to_string())),
            Ok(Message::Close(f)) => {
                return Err(ServeError::Protocol(format!(
                    "the server closed the connection{}",
                    f.map(|f| format!(" ({}: {})", f.code, f.reason))
                        .unwrap_or_default()
                )));
            }
            Ok(_) => continue,
            Err(e) => return Err(ServeError::ws("reading the server's reply", e)),
        }
    }
}
