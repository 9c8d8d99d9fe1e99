//! The observation and reply dictionaries of the openpi websocket protocol, as fact fills them.
//!
//! A request is a msgpack map. Its keys are configurable per deployment ([`ObservationKeys`]);
//! the defaults follow openpi's LIBERO example (`observation/image`, `observation/state`,
//! `prompt`) and add the force keys:
//!
//! | key (default) | value |
//! |---|---|
//! | `observation/image`, `observation/wrist_image` | uint8 `(H, W, 3)`, any size (resized to the model's) |
//! | `observation/state` | numbers `(state_dim,)` |
//! | `observation/wrench` | numbers `(27, 6)`: the current F/T window, or `(n, 27, 6)`: the `n` windows since the last request, oldest first, the current one last |
//! | `observation/wrench_history` | optional `(30, 27, 6)`: the whole history, replacing the one the server keeps |
//! | `prompt` | string (optional when the server has a default prompt) |
//! | `reset` | optional bool: this observation starts a new episode |
//! | `noise_seed` | optional unsigned integer: the sampler's seed for this call |
//!
//! The server keeps each connection's F/T history, so a client at 15 Hz sends one window per
//! request, and a client that executes 8 actions per chunk sends the 8 windows since its last
//! request. An episode starts as the simulator starts one: the first window fills the history.
//!
//! The reply holds `actions` (float32 `(horizon, action_dim)`), `policy_timing: {infer_ms}` and
//! `server_timing: {infer_ms, prev_total_ms}` (the latter from the second request on).

use fact_core::{
    CONTROL_HZ, FT_HZ, ForceWindow, HISTORY_LEN, Image, Observation, POLICY_HZ, WINDOW_LEN,
    WRENCH_DIM, call_seed,
};
use rmpv::Value;
use serde::{Deserialize, Serialize};

use crate::ServeError;
use crate::wire::{self, NdArray, get, kind_of, map};

/// Which request keys carry what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ObservationKeys {
    /// Camera images, in the model's camera order (exterior first, then wrist).
    pub images: Vec<String>,
    /// Proprioceptive state.
    pub state: String,
    /// The current F/T window, or the windows since the last request.
    pub wrench: String,
    /// An optional full F/T history.
    pub history: String,
    /// The language instruction.
    pub prompt: String,
    /// The new-episode flag.
    pub reset: String,
    /// The sampler's seed.
    pub noise_seed: String,
}

impl Default for ObservationKeys {
    fn default() -> Self {
        Self {
            images: vec!["observation/image".into(), "observation/wrist_image".into()],
            state: "observation/state".into(),
            wrench: "observation/wrench".into(),
            history: "observation/wrench_history".into(),
            prompt: "prompt".into(),
            reset: "reset".into(),
            noise_seed: "noise_seed".into(),
        }
    }
}

impl ObservationKeys {
    /// Every key must be non-empty and distinct.
    pub fn validate(&self, cameras: usize) -> Result<(), ServeError> {
        if self.images.len() != cameras {
            return Err(ServeError::Config {
                field: "keys.images".into(),
                message: format!(
                    "the model has {cameras} cameras but {} image keys are configured ({:?})",
                    self.images.len(),
                    self.images
                ),
            });
        }
        let all = self.all();
        for (i, k) in all.iter().enumerate() {
            if k.is_empty() {
                return Err(ServeError::Config {
                    field: "keys".into(),
                    message: "an observation key is empty".into(),
                });
            }
            if all[..i].contains(k) {
                return Err(ServeError::Config {
                    field: "keys".into(),
                    message: format!("key {k:?} is configured twice"),
                });
            }
        }
        Ok(())
    }

    fn all(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.images.iter().map(String::as_str).collect();
        v.extend([
            self.state.as_str(),
            self.wrench.as_str(),
            self.history.as_str(),
            self.prompt.as_str(),
            self.reset.as_str(),
            self.noise_seed.as_str(),
        ]);
        v
    }
}

/// What a request must fit: the model's shapes.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// Cameras.
    pub cameras: usize,
    /// The model's square image size (inputs of other sizes are resized).
    pub image_size: usize,
    /// State values.
    pub state_dim: usize,
    /// Actions per chunk.
    pub horizon: usize,
    /// Values per action.
    pub action_dim: usize,
    /// Whether the model reads force (the wrench key is then required).
    pub uses_force: bool,
    /// The force method's name.
    pub force: String,
    /// What the actions are, for the metadata's `action_space` (none: fact's simulated
    /// Franka's 15 Hz pose steps and gripper).
    pub actions: Option<String>,
}

impl ModelSpec {
    /// The shapes the fuzz target and the decoder tests use: 2 cameras, 14 state values, FACT.
    pub fn fuzz() -> Self {
        Self {
            cameras: 2,
            image_size: 16,
            state_dim: 14,
            horizon: 4,
            action_dim: 7,
            uses_force: true,
            force: "fact".into(),
            actions: None,
        }
    }

    /// The spec of a policy config.
    #[cfg(feature = "server")]
    pub fn of(c: &fact_policy::PolicyConfig) -> Self {
        Self {
            cameras: c.vision.cameras,
            image_size: c.vision.image_size,
            state_dim: c.state_dim,
            horizon: c.horizon,
            action_dim: c.action_dim,
            uses_force: c.force.enabled(),
            force: c.force.label(),
            actions: None,
        }
    }
}

/// The metadata frame a client reads on connect.
pub fn metadata(
    spec: &ModelSpec,
    keys: &ObservationKeys,
    prompt: Option<&str>,
    max_message_bytes: usize,
    action_frame: fact_core::ActionFrame,
) -> Value {
    let shape = |dims: &[Option<usize>]| {
        Value::Array(
            dims.iter()
                .map(|d| d.map_or(Value::Nil, |d| Value::from(d as u64)))
                .collect(),
        )
    };
    let field = |dtype: &str, dims: &[Option<usize>], required: bool| {
        map(vec![
            ("dtype", Value::from(dtype)),
            ("shape", shape(dims)),
            ("required", Value::Boolean(required)),
        ])
    };
    let mut obs: Vec<(&str, Value)> = keys
        .images
        .iter()
        .map(|k| (k.as_str(), field("|u1", &[None, None, Some(3)], true)))
        .collect();
    obs.push((
        keys.state.as_str(),
        field("<f4", &[Some(spec.state_dim)], true),
    ));
    obs.push((
        keys.wrench.as_str(),
        field(
            "<f4",
            &[Some(WINDOW_LEN), Some(WRENCH_DIM)],
            spec.uses_force,
        ),
    ));
    obs.push((
        keys.history.as_str(),
        field(
            "<f4",
            &[Some(HISTORY_LEN), Some(WINDOW_LEN), Some(WRENCH_DIM)],
            false,
        ),
    ));
    obs.push((
        keys.prompt.as_str(),
        map(vec![
            ("dtype", Value::from("str")),
            ("required", Value::Boolean(prompt.is_none())),
        ]),
    ));
    obs.push((keys.reset.as_str(), field("|b1", &[], false)));
    obs.push((keys.noise_seed.as_str(), field("<u8", &[], false)));
    let text = |s: &str| Value::from(s);
    map(vec![
        ("server", text("fact")),
        ("version", text(env!("CARGO_PKG_VERSION"))),
        ("action_horizon", Value::from(spec.horizon as u64)),
        ("action_dim", Value::from(spec.action_dim as u64)),
        (
            "action_space",
            text(&spec.actions.clone().unwrap_or_else(|| {
                format!(
                    "per 15 Hz step: dx dy dz (m) and d-alpha (axis-angle, rad) in the robot \
                     base frame, the translation relative to the {}, the rotation to the \
                     reference orientation, then gripper",
                    match action_frame {
                        fact_core::ActionFrame::Reference =>
                            "commanded reference (a delta of the target pose)",
                        fact_core::ActionFrame::Measured => "measured pose",
                    }
                )
            })),
        ),
        ("action_frame", text(action_frame.name())),
        ("observation", map(obs)),
        (
            "keys",
            Value::Map(
                [
                    (
                        "images",
                        Value::Array(keys.images.iter().map(|k| text(k)).collect()),
                    ),
                    ("state", text(&keys.state)),
                    ("wrench", text(&keys.wrench)),
                    ("history", text(&keys.history)),
                    ("prompt", text(&keys.prompt)),
                    ("reset", text(&keys.reset)),
                    ("noise_seed", text(&keys.noise_seed)),
                ]
                .into_iter()
                .map(|(k, v)| (text(k), v))
                .collect(),
            ),
        ),
        (
            "rates",
            map(vec![
                ("policy_hz", Value::F64(POLICY_HZ)),
                ("ft_hz", Value::F64(FT_HZ)),
                ("control_hz", Value::F64(CONTROL_HZ)),
            ]),
        ),
        ("window_len", Value::from(WINDOW_LEN as u64)),
        ("history_len", Value::from(HISTORY_LEN as u64)),
        ("wrench_dim", Value::from(WRENCH_DIM as u64)),
        ("image_size", Value::from(spec.image_size as u64)),
        ("force", text(&spec.force)),
        ("uses_force", Value::Boolean(spec.uses_force)),
        ("prompt", prompt.map_or(Value::Nil, text)),
        ("max_message_bytes", Value::from(max_message_bytes as u64)),
    ])
}

/// One decoded request.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The observation, with the connection's F/T history.
    pub obs: Observation,
    /// The sampler's seed.
    pub seed: u64,
    /// Whether it starts a new episode (the policy's caches must be cleared).
    pub reset: bool,
}

/// One connection's state: its F/T stream and call count.
#[derive(Debug, Clone)]
pub struct Session {
    /// The history and current window of the running episode; none before the first request
    /// and after a reset.
    stream: Option<(Vec<ForceWindow>, ForceWindow)>,
    /// Seed of this connection's default noise seeds.
    seed: u64,
    /// Requests served in this connection.
    calls: u64,
}

impl Session {
    /// A fresh connection; `seed` feeds the noise seeds of requests without `noise_seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            stream: None,
            seed,
            calls: 0,
        }
    }

    /// Requests decoded so far.
    pub fn calls(&self) -> u64 {
        self.calls
    }

    /// Decode a request's raw bytes (msgpack, then [`Session::decode`]).
    pub fn decode_bytes(
        &mut self,
        bytes: &[u8],
        keys: &ObservationKeys,
        spec: &ModelSpec,
        default_prompt: Option<&str>,
    ) -> Result<Request, ServeError> {
        self.decode(&wire::unpack(bytes)?, keys, spec, default_prompt)
    }

    /// Decode a request against the model's shapes. The session changes only when the whole
    /// request is valid.
    pub fn decode(
        &mut self,
        v: &Value,
        keys: &ObservationKeys,
        spec: &ModelSpec,
        default_prompt: Option<&str>,
    ) -> Result<Request, ServeError> {
        let Value::Map(m) = v else {
            return Err(ServeError::Protocol(format!(
                "a request must be a map of observations, got {}",
                kind_of(v)
            )));
        };
        let reset = match get(m, &keys.reset) {
            None | Some(Value::Nil) => false,
            Some(r) => wire::scalar(r).map_err(|e| ServeError::key(&keys.reset, e))? != 0.0,
        };
        let images = keys
            .images
            .iter()
            .map(|k| image(m, k))
            .collect::<Result<Vec<_>, _>>()?;
        let state =
            array(m, &keys.state)?.ok_or_else(|| ServeError::key(&keys.state, "missing"))?;
        if state.len() != spec.state_dim {
            return Err(ServeError::key(
                &keys.state,
                format!(
                    "the model expects {} values, got shape {:?}",
                    spec.state_dim, state.shape
                ),
            ));
        }
        let state = state
            .to_f32()
            .map_err(|e| ServeError::key(&keys.state, e))?;
        let instruction = match get(m, &keys.prompt) {
            Some(Value::String(s)) => s
                .as_str()
                .ok_or_else(|| ServeError::key(&keys.prompt, "not valid UTF-8"))?
                .to_string(),
            Some(Value::Binary(b)) => String::from_utf8(b.clone())
                .map_err(|_| ServeError::key(&keys.prompt, "not valid UTF-8"))?,
            Some(other) => {
                return Err(ServeError::key(
                    &keys.prompt,
                    format!("expected a string, got {}", kind_of(other)),
                ));
            }
            None => default_prompt
                .ok_or_else(|| {
                    ServeError::key(
                        &keys.prompt,
                        "missing (and the server has no default prompt)",
                    )
                })?
                .to_string(),
        };
        let new_windows = match array(m, &keys.wrench)? {
            Some(a) => windows(&a, &keys.wrench)?,
            None if spec.uses_force => {
                return Err(ServeError::key(
                    &keys.wrench,
                    format!(
                        "missing: this model reads force ({}); send the current F/T window, \
                         ({WINDOW_LEN}, {WRENCH_DIM}) numbers",
                        spec.force
                    ),
                ));
            }
            None => vec![ForceWindow::zeros()],
        };
        let given_history = match array(m, &keys.history)? {
            Some(a) => {
                if a.shape != [HISTORY_LEN, WINDOW_LEN, WRENCH_DIM] {
                    return Err(ServeError::key(
                        &keys.history,
                        format!(
                            "expected shape [{HISTORY_LEN}, {WINDOW_LEN}, {WRENCH_DIM}], got {:?}",
                            a.shape
                        ),
                    ));
                }
                Some(windows(&a, &keys.history)?)
            }
            None => None,
        };
        let seed = match get(m, &keys.noise_seed) {
            None | Some(Value::Nil) => None,
            Some(s) => Some(wire::uint(s).map_err(|e| ServeError::key(&keys.noise_seed, e))?),
        };
        // The F/T stream: the episode's first window fills the history, as the simulator does.
        let mut stream = match (&self.stream, reset) {
            (Some(s), false) => s.clone(),
            _ => (
                vec![new_windows[0].clone(); HISTORY_LEN],
                new_windows[0].clone(),
            ),
        };
        let fresh = self.stream.is_none() || reset;
        for w in new_windows.into_iter().skip(usize::from(fresh)) {
            let current = std::mem::replace(&mut stream.1, w);
            stream.0.remove(0);
            stream.0.push(current);
        }
        if let Some(h) = given_history {
            stream.0 = h;
        }
        let seed = seed.unwrap_or_else(|| call_seed(self.seed, self.calls));
        self.calls += 1;
        self.stream = Some(stream.clone());
        Ok(Request {
            obs: Observation {
                images,
                state,
                wrench: stream.1,
                history: stream.0,
                instruction,
            },
            seed,
            reset: fresh,
        })
    }
}

/// The array under `key`, if present; an error when it is there but not an array.
fn array(m: &[(Value, Value)], key: &str) -> Result<Option<NdArray>, ServeError> {
    match get(m, key) {
        None | Some(Value::Nil) => Ok(None),
        Some(v) => match NdArray::from_value(v) {
            Some(a) => a.map(Some).map_err(|e| ServeError::key(key, e)),
            None => Err(ServeError::key(
                key,
                format!("expected a numpy array, got {}", kind_of(v)),
            )),
        },
    }
}

/// A uint8 `(H, W, 3)` image.
fn image(m: &[(Value, Value)], key: &str) -> Result<Image, ServeError> {
    let a = array(m, key)?.ok_or_else(|| ServeError::key(key, "missing"))?;
    if a.dtype.kind != wire::Kind::UInt || a.dtype.size != 1 {
        return Err(ServeError::key(
            key,
            format!("expected uint8 (|u1) pixels, got {}", a.dtype.name()),
        ));
    }
    match a.shape[..] {
        [h, w, 3] if h > 0 && w > 0 => {
            Image::new(h, w, a.data).map_err(|e| ServeError::key(key, e.to_string()))
        }
        _ => Err(ServeError::key(
            key,
            format!("expected shape [H, W, 3], got {:?}", a.shape),
        )),
    }
}

/// F/T windows from `(27, 6)` or `(n, 27, 6)` numbers.
fn windows(a: &NdArray, key: &str) -> Result<Vec<ForceWindow>, ServeError> {
    let n = match a.shape[..] {
        [WINDOW_LEN, WRENCH_DIM] => 1,
        [n, WINDOW_LEN, WRENCH_DIM] if n >= 1 => n,
        _ => {
            return Err(ServeError::key(
                key,
                format!(
                    "expected shape [{WINDOW_LEN}, {WRENCH_DIM}] or [n, {WINDOW_LEN}, {WRENCH_DIM}], got {:?}",
                    a.shape
                ),
            ));
        }
    };
    let values = a.to_f32().map_err(|e| ServeError::key(key, e))?;
    // More than a history's worth: only the last HISTORY_LEN + 1 windows can matter.
    let skip = n.saturating_sub(HISTORY_LEN + 1);
    Ok(values
        .chunks_exact(ForceWindow::LEN)
        .skip(skip)
        .map(|c| ForceWindow(c.to_vec()))
        .collect())
}

/// Timing of one served request (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// The model's own sampling time.
    pub policy_infer_ms: f64,
    /// From the request's arrival to its reply's encoding.
    pub server_infer_ms: f64,
    /// The whole previous request, arrival to reply sent (none on the first request).
    pub prev_total_ms: Option<f64>,
}

/// The reply to a request.
pub fn reply(actions: &NdArray, timing: &Timing) -> Value {
    let mut server = vec![("infer_ms", Value::F64(timing.server_infer_ms))];
    if let Some(p) = timing.prev_total_ms {
        server.push(("prev_total_ms", Value::F64(p)));
    }
    map(vec![
        ("actions", actions.to_value()),
        (
            "policy_timing",
            map(vec![("infer_ms", Value::F64(timing.policy_infer_ms))]),
        ),
        ("server_timing", map(server)),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::key_text;

    fn spec() -> ModelSpec {
        ModelSpec {
            cameras: 2,
            image_size: 8,
            state_dim: 3,
            horizon: 4,
            action_dim: 7,
            uses_force: true,
            force: "fact".into(),
            actions: None,
        }
    }

    fn window(v: f32) -> Vec<f32> {
        vec![v; ForceWindow::LEN]
    }

    fn request(windows: &[f32], reset: bool) -> Value {
        let keys = ObservationKeys::default();
        let img = NdArray {
            dtype: wire::DType::parse("|u1").unwrap(),
            shape: vec![5, 6, 3],
            data: vec![7; 90],
        };
        let w: Vec<f32> = windows.iter().flat_map(|&v| window(v)).collect();
        let shape = if windows.len() == 1 {
            vec![WINDOW_LEN, WRENCH_DIM]
        } else {
            vec![windows.len(), WINDOW_LEN, WRENCH_DIM]
        };
        map(vec![
            (keys.images[0].as_str(), img.to_value()),
            (keys.images[1].as_str(), img.to_value()),
            (
                keys.state.as_str(),
                NdArray::from_f32(vec![3], &[0.1, 0.2, 0.3]).to_value(),
            ),
            (
                keys.wrench.as_str(),
                NdArray::from_f32(shape, &w).to_value(),
            ),
            (keys.prompt.as_str(), Value::from("press the button")),
            (keys.reset.as_str(), Value::Boolean(reset)),
        ])
    }

    #[test]
    fn the_server_keeps_the_history_as_the_simulator_does() {
        let keys = ObservationKeys::default();
        let mut s = Session::new(1);
        let r = s
            .decode(&request(&[1.0], false), &keys, &spec(), None)
            .unwrap();
        assert!(r.reset);
        assert_eq!(r.obs.history, vec![ForceWindow(window(1.0)); HISTORY_LEN]);
        // Three windows since the last call: they shift in, the last one is current.
        let r = s
            .decode(&request(&[2.0, 3.0, 4.0], false), &keys, &spec(), None)
            .unwrap();
        assert!(!r.reset);
        assert_eq!(r.obs.wrench, ForceWindow(window(4.0)));
        let tail: Vec<f32> = r.obs.history[HISTORY_LEN - 3..]
            .iter()
            .map(|w| w.0[0])
            .collect();
        assert_eq!(tail, vec![1.0, 2.0, 3.0]);
        assert_eq!(r.obs.images[0].height, 5);
        assert_eq!(r.obs.instruction, "press the button");
        // A reset starts over from the new window.
        let r = s
            .decode(&request(&[9.0], true), &keys, &spec(), None)
            .unwrap();
        assert!(r.reset);
        assert_eq!(r.obs.history, vec![ForceWindow(window(9.0)); HISTORY_LEN]);
        // Default seeds differ per call and come from the session seed.
        let mut t = Session::new(1);
        let a = t
            .decode(&request(&[1.0], false), &keys, &spec(), None)
            .unwrap();
        assert_eq!(a.seed, call_seed(1, 0));
        assert_ne!(
            a.seed,
            t.decode(&request(&[1.0], false), &keys, &spec(), None)
                .unwrap()
                .seed
        );
    }

    #[test]
    fn bad_requests_name_the_key_and_leave_the_session_alone() {
        let keys = ObservationKeys::default();
        let mut s = Session::new(1);
        s.decode(&request(&[1.0], false), &keys, &spec(), None)
            .unwrap();
        let good = request(&[2.0], false);
        let edit = |key: &str, v: Value| {
            let Value::Map(mut m) = good.clone() else {
                unreachable!()
            };
            m.retain(|(k, _)| key_text(k) != key);
            if !v.is_nil() {
                m.push((Value::from(key), v));
            }
            Value::Map(m)
        };
        let cases = [
            (
                edit("observation/state", Value::Nil),
                "observation/state",
                "missing",
            ),
            (
                edit(
                    "observation/state",
                    NdArray::from_f32(vec![2], &[0.0, 1.0]).to_value(),
                ),
                "observation/state",
                "expects 3 values",
            ),
            (
                edit(
                    "observation/image",
                    NdArray::from_f32(vec![2, 2, 3], &[0.0; 12]).to_value(),
                ),
                "observation/image",
                "uint8",
            ),
            (
                edit(
                    "observation/wrench",
                    NdArray::from_f32(vec![26, 6], &[0.0; 156]).to_value(),
                ),
                "observation/wrench",
                "expected shape",
            ),
            (
                edit("observation/wrench", Value::Nil),
                "observation/wrench",
                "reads force",
            ),
            (
                edit("prompt", Value::from(3)),
                "prompt",
                "expected a string",
            ),
            (edit("prompt", Value::Nil), "prompt", "no default prompt"),
            (
                edit("noise_seed", Value::from(-4)),
                "noise_seed",
                "unsigned",
            ),
            (
                edit("observation/state", Value::from("x")),
                "observation/state",
                "numpy array",
            ),
        ];
        for (req, key, why) in cases {
            let e = s
                .decode(&req, &keys, &spec(), None)
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains(why), "{key}: {e}");
        }
        assert_eq!(s.calls(), 1);
        assert!(s.decode(&Value::from(1), &keys, &spec(), None).is_err());
        let r = s
            .decode(&edit("prompt", Value::Nil), &keys, &spec(), Some("default"))
            .unwrap();
        assert_eq!(r.obs.instruction, "default");
        // The stream continued from the last good request.
        assert_eq!(r.obs.history[HISTORY_LEN - 1], ForceWindow(window(1.0)));
    }

    #[test]
    fn keys_must_fit_the_model() {
        let k = ObservationKeys::default();
        assert!(k.validate(2).is_ok());
        assert!(
            k.validate(1)
                .unwrap_err()
                .to_string()
                .contains("2 image keys")
        );
        let dup = ObservationKeys {
            state: "prompt".into(),
            ..Default::default()
        };
        assert!(dup.validate(2).unwrap_err().to_string().contains("twice"));
    }
}
