//! The policy server: openpi's protocol, remote actions equal to in-process ones, per-client
//! F/T histories, health check, API keys, bad input answered and contained.

use std::io::{Read, Write};
use std::net::TcpStream;

use fact_core::{ForceWindow, Observation, WINDOW_LEN, WRENCH_DIM};
use fact_policy::Policy;
use fact_serve::wire::{self, NdArray, map};
use fact_serve::{Client, ServeConfig, ServeError, Server, ServerHandle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use tungstenite::Message;
use tungstenite::protocol::frame::coding::CloseCode;

mod common;
use common::policy;

fn serve(config: ServeConfig) -> ServerHandle {
    Server::bind("127.0.0.1:0", policy(), config)
        .unwrap()
        .spawn()
}

fn window(rng: &mut ChaCha8Rng, fz: f32) -> ForceWindow {
    ForceWindow(
        (0..WINDOW_LEN * WRENCH_DIM)
            .map(|i| if i % WRENCH_DIM == 2 { fz } else { 0.0 } + rng.random_range(-0.05..0.05))
            .collect(),
    )
}

/// An episode's observations as the simulator makes them: the first window fills the
/// history, then one window per 15 Hz step.
fn episode(p: &Policy, seed: u64, steps: usize) -> Vec<Observation> {
    let c = p.config();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut o = Observation::blank(c.vision.cameras, 20, c.state_dim, "insert the plug");
    let w = window(&mut rng, 0.0);
    o.history = vec![w.clone(); fact_core::HISTORY_LEN];
    o.wrench = w;
    let mut out = vec![o.clone()];
    for s in 0..steps {
        o.push_window(window(&mut rng, -0.5 * s as f32));
        o.state = (0..c.state_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        for img in &mut o.images {
            img.rgb
                .iter_mut()
                .for_each(|v| *v = rng.random_range(0..=255));
        }
        out.push(o.clone());
    }
    out
}

#[test]
fn remote_actions_equal_in_process_actions_with_the_server_keeping_the_history() {
    let server = serve(ServeConfig::default());
    let local = policy();
    let mut client = Client::connect(&server.url(), None).unwrap();
    let info = client.info().clone();
    assert_eq!(
        (info.horizon, info.action_dim),
        (local.config().horizon, local.config().action_dim)
    );
    let Value::Map(meta) = client.metadata() else {
        panic!("metadata is not a map")
    };
    assert_eq!(wire::get(meta, "uses_force"), Some(&Value::Boolean(true)));
    assert_eq!(
        wire::get(meta, "action_frame"),
        Some(&Value::from("measured"))
    );
    let obs = episode(&local, 3, 12);
    for run in 0..2 {
        // Calls every 1, 3 or 4 steps: the client sends only the windows since its last call.
        let mut calls = 0;
        local.reset();
        client.reset();
        for (i, o) in obs.iter().enumerate() {
            if ![0, 1, 4, 8, 11].contains(&i) {
                continue;
            }
            let seed = 100 + i as u64;
            let remote = client.infer(o, Some(seed)).unwrap();
            let here = local.predict(o, seed).unwrap();
            assert_eq!(remote, here, "run {run}, step {i}");
            calls += 1;
        }
        assert_eq!(calls, 5);
        let t = client.last_timing().unwrap();
        assert!(t.policy_infer_ms > 0.0 && t.server_infer_ms >= t.policy_infer_ms);
        assert!(t.prev_total_ms.is_some());
    }
    // The history matters: the same last observation with another past gives other actions.
    let other = episode(&local, 4, 12);
    let mut fresh = other[11].clone();
    fresh.images = obs[11].images.clone();
    fresh.state = obs[11].state.clone();
    fresh.wrench = obs[11].wrench.clone();
    assert_ne!(
        local.predict(&fresh, 111).unwrap(),
        local.predict(&obs[11], 111).unwrap()
    );
}

#[test]
fn several_clients_at_once_each_with_its_own_episode() {
    let server = serve(ServeConfig::default());
    let url = server.url();
    let handles: Vec<_> = (0..4u64)
        .map(|c| {
            let url = url.clone();
            std::thread::spawn(move || {
                let local = policy();
                let mut client = Client::connect(&url, None).unwrap();
                for (i, o) in episode(&local, c, 5).iter().enumerate() {
                    let seed = c * 1000 + i as u64;
                    assert_eq!(
                        client.infer(o, Some(seed)).unwrap(),
                        local.predict(o, seed).unwrap(),
                        "client {c}, step {i}"
                    );
                }
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap();
    }
}

fn http_get(addr: std::net::SocketAddr, path: &str, headers: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n{headers}\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[test]
fn a_handshake_in_progress_holds_no_slot() {
    // A client that sent its request line and stalls (or is refused) must not take the only
    // slot from one that completes its handshake.
    let server = serve(ServeConfig {
        api_key: Some("k".into()),
        max_clients: 1,
        ..Default::default()
    });
    let mut stalled = TcpStream::connect(server.addr()).unwrap();
    stalled.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n").unwrap();
    std::thread::sleep(std::time::Duration::from_millis(100));
    let client = Client::connect(&server.url(), Some("k"));
    assert!(client.is_ok(), "{:?}", client.err().map(|e| e.to_string()));
    assert_eq!(server.active_clients(), 1);
    drop(stalled);
}

#[test]
fn health_check_api_key_and_client_limit() {
    let server = serve(ServeConfig {
        api_key: Some("s3cret".into()),
        max_clients: 1,
        ..Default::default()
    });
    let health = http_get(server.addr(), "/healthz", "");
    assert!(health.starts_with("HTTP/1.1 200"), "{health}");
    assert!(health.ends_with("\r\n\r\nOK\n"), "{health}");
    for key in [None, Some("wrong")] {
        let e = Client::connect(&server.url(), key)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("401") && e.contains("API key"), "{key:?}: {e}");
    }
    let client = Client::connect(&server.url(), Some("s3cret")).unwrap();
    // A second client while the first is connected: refused with 503.
    let e = Client::connect(&server.url(), Some("s3cret"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("503") && e.contains("limit of 1"), "{e}");
    client.close();
    // Its slot frees once it has left.
    let mut ok = false;
    for _ in 0..100 {
        if server.active_clients() == 0 {
            ok = Client::connect(&server.url(), Some("s3cret")).is_ok();
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    assert!(ok, "the slot was not freed");
}

/// Send `msg` on a fresh raw connection; return the text error frame and the close code.
fn refused(url: &str, msg: Message) -> (String, Option<CloseCode>) {
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    let meta = ws.read().unwrap();
    assert!(meta.is_binary());
    ws.send(msg).unwrap();
    let text = match ws.read().unwrap() {
        Message::Text(t) => t.to_string(),
        other => panic!("expected a text error frame, got {other:?}"),
    };
    let code = loop {
        match ws.read() {
            Ok(Message::Close(f)) => break f.map(|f| f.code),
            Ok(_) => continue,
            Err(e) => panic!("no close frame: {e}"),
        }
    };
    (text, code)
}

fn good_request(p: &Policy) -> Vec<(String, Value)> {
    let o = &episode(p, 9, 0)[0];
    let img = |k: usize| NdArray {
        dtype: wire::DType::parse("|u1").unwrap(),
        shape: vec![o.images[k].height, o.images[k].width, 3],
        data: o.images[k].rgb.clone(),
    };
    vec![
        ("observation/image".into(), img(0).to_value()),
        ("observation/wrist_image".into(), img(1).to_value()),
        (
            "observation/state".into(),
            NdArray::from_f32(vec![o.state.len()], &o.state).to_value(),
        ),
        (
            "observation/wrench".into(),
            NdArray::from_f32(vec![WINDOW_LEN, WRENCH_DIM], &o.wrench.0).to_value(),
        ),
        ("prompt".into(), Value::from("insert the plug")),
    ]
}

fn with(p: &Policy, key: &str, v: Option<Value>) -> Message {
    let mut m = good_request(p);
    m.retain(|(k, _)| k != key);
    if let Some(v) = v {
        m.push((key.to_string(), v));
    }
    let v = Value::Map(m.into_iter().map(|(k, v)| (Value::from(k), v)).collect());
    Message::binary(wire::pack(&v))
}

#[test]
fn bad_requests_get_a_named_error_and_close_1011_and_disturb_no_one() {
    let server = serve(ServeConfig {
        max_message_bytes: 64 << 10,
        ..Default::default()
    });
    let p = policy();
    // A client mid-episode before, during and after the bad requests.
    let mut bystander = Client::connect(&server.url(), None).unwrap();
    let obs = episode(&p, 1, 6);
    assert_eq!(
        bystander.infer(&obs[0], Some(1)).unwrap(),
        p.predict(&obs[0], 1).unwrap()
    );
    let f64_state = NdArray {
        dtype: wire::DType::parse("<f8").unwrap(),
        shape: vec![2],
        data: vec![0; 16],
    };
    let cases: Vec<(Message, &str)> = vec![
        (Message::binary(vec![0xc1, 0x00, 0x01]), "malformed msgpack"),
        (
            Message::binary(wire::pack(&Value::from(3))),
            "must be a map",
        ),
        (
            with(&p, "observation/state", None),
            "\"observation/state\": missing",
        ),
        (
            with(&p, "observation/state", Some(f64_state.to_value())),
            "\"observation/state\": the model expects",
        ),
        (
            with(
                &p,
                "observation/image",
                Some(NdArray::from_f32(vec![4, 4, 3], &[0.0; 48]).to_value()),
            ),
            "\"observation/image\": expected uint8 (|u1) pixels, got <f4",
        ),
        (
            with(
                &p,
                "observation/wrench",
                Some(NdArray::from_f32(vec![6, 27], &[0.0; 162]).to_value()),
            ),
            "\"observation/wrench\": expected shape",
        ),
        (
            with(
                &p,
                "observation/wrench",
                Some(Value::Map(vec![
                    (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                    (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 8])),
                    (Value::Binary(b"dtype".to_vec()), Value::from("<c8")),
                    (
                        Value::Binary(b"shape".to_vec()),
                        Value::Array(vec![Value::from(1)]),
                    ),
                ])),
            ),
            "(complex) is not supported",
        ),
        (
            with(&p, "observation/wrench", None),
            "\"observation/wrench\": missing",
        ),
        (
            Message::binary(vec![0u8; 100 << 10]),
            "exceeds the limit of 65536",
        ),
        (Message::text("{}"), "expected a binary msgpack frame"),
    ];
    for (i, (msg, want)) in cases.into_iter().enumerate() {
        let (text, code) = refused(&server.url(), msg);
        assert!(text.contains(want), "case {i}: {text:?} lacks {want:?}");
        assert_eq!(code, Some(CloseCode::Error), "case {i}");
        // The bystander's episode goes on undisturbed.
        let o = &obs[1 + i % 5];
        let seed = 10 + i as u64;
        assert!(bystander.infer(o, Some(seed)).is_ok(), "case {i}");
    }
    // And the server still takes new clients, with the same answers as in-process.
    let mut late = Client::connect(&server.url(), None).unwrap();
    assert_eq!(
        late.infer(&obs[0], Some(5)).unwrap(),
        p.predict(&obs[0], 5).unwrap()
    );
    // The Rust client reports a server error as such.
    let e = late
        .request(&map(vec![("prompt", Value::from(1))]))
        .unwrap_err();
    assert!(matches!(e, ServeError::Server(_)), "{e}");
}

/// Whether a read ended by its timeout (no data yet), not by the peer.
fn timed_out(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}

/// What the server sent on `s` until it closed the connection (end of file or an error), or
/// `None` if it kept it open past `within`.
fn read_until_closed(s: &mut TcpStream, within: std::time::Duration) -> Option<Vec<u8>> {
    let t = std::time::Instant::now();
    s.set_read_timeout(Some(std::time::Duration::from_millis(20)))
        .unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while t.elapsed() < within {
        match s.read(&mut buf) {
            Ok(0) => return Some(got),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if timed_out(&e) => continue,
            Err(_) => return Some(got),
        }
    }
    None
}

/// Whether the server closed `s` within `within`.
fn closed_within(s: &mut TcpStream, within: std::time::Duration) -> bool {
    read_until_closed(s, within).is_some()
}

#[test]
fn slow_handshakes_are_cut_off_and_bounded_while_others_are_served() {
    let ms = std::time::Duration::from_millis;
    let server = serve(ServeConfig {
        max_handshakes: 4,
        handshake_timeout: ms(400),
        ..Default::default()
    });
    let p = policy();
    let obs = episode(&p, 3, 2);
    // Two clients trickle their request head a byte at a time; one honest client is served
    // meanwhile.
    let mut slow: Vec<TcpStream> = (0..2)
        .map(|_| TcpStream::connect(server.addr()).unwrap())
        .collect();
    for s in &mut slow {
        s.write_all(b"GET / HTTP/1.1\r\n").unwrap();
    }
    let mut honest = Client::connect(&server.url(), None).unwrap();
    for s in &mut slow {
        for _ in 0..3 {
            let _ = s.write_all(b"X");
            std::thread::sleep(ms(20));
        }
    }
    assert_eq!(
        honest.infer(&obs[1], Some(2)).unwrap(),
        p.predict(&obs[1], 2).unwrap()
    );
    // Their deadline is for the whole head, however slowly it comes.
    for s in &mut slow {
        assert!(
            closed_within(s, ms(1500)),
            "a trickling handshake outlived its deadline"
        );
    }
    // Handshakes beyond the bound are closed at once: four stalled ones fill it.
    let mut stalled: Vec<TcpStream> = (0..4)
        .map(|_| {
            let mut s = TcpStream::connect(server.addr()).unwrap();
            s.write_all(b"GET / HTTP/1.1\r\n").unwrap();
            s
        })
        .collect();
    std::thread::sleep(ms(50));
    let mut fifth = TcpStream::connect(server.addr()).unwrap();
    assert!(
        closed_within(&mut fifth, ms(300)),
        "a handshake beyond the bound was kept"
    );
    // The connected client is served throughout.
    assert_eq!(
        honest.infer(&obs[2], Some(3)).unwrap(),
        p.predict(&obs[2], 3).unwrap()
    );
    for s in &mut stalled {
        assert!(closed_within(s, ms(1500)));
    }
    // Once they are gone, new clients get in.
    let mut late = Client::connect(&server.url(), None).unwrap();
    assert!(late.infer(&obs[0], Some(1)).is_ok());
}

#[test]
fn idle_and_half_frame_clients_lose_their_slots_and_a_live_idle_one_stays() {
    let ms = std::time::Duration::from_millis;
    let server = serve(ServeConfig {
        max_clients: 3,
        idle_timeout: ms(400),
        ..Default::default()
    });
    let p = policy();
    let obs = episode(&p, 4, 1);
    // A client that reads its metadata and then does nothing at all (never reads, so it
    // answers no ping).
    let (mut silent, _) = tungstenite::connect(server.url()).unwrap();
    assert!(silent.read().unwrap().is_binary());
    // One that sends half a frame: a binary frame announcing 1000 bytes, 10 of them sent.
    let (mut half, _) = tungstenite::connect(server.url()).unwrap();
    assert!(half.read().unwrap().is_binary());
    {
        let s = match half.get_mut() {
            tungstenite::stream::MaybeTlsStream::Plain(s) => s,
            _ => unreachable!("plain ws"),
        };
        s.write_all(&[0x82, 0x80 | 126, 0x03, 0xe8, 1, 2, 3, 4])
            .unwrap();
        s.write_all(&[0u8; 10]).unwrap();
    }
    // A live client idle between episodes: it keeps reading, so it answers the pings.
    let (mut live, _) = tungstenite::connect(server.url()).unwrap();
    assert!(live.read().unwrap().is_binary());
    match live.get_mut() {
        tungstenite::stream::MaybeTlsStream::Plain(s) => s.set_read_timeout(Some(ms(20))).unwrap(),
        _ => unreachable!("plain ws"),
    }
    assert_eq!(server.active_clients(), 3);
    let t = std::time::Instant::now();
    while t.elapsed() < ms(1500) {
        match live.read() {
            Ok(_) => {}
            Err(tungstenite::Error::Io(e)) if timed_out(&e) => {}
            Err(e) => panic!("the live idle client was dropped: {e}"),
        }
    }
    // The silent and the half-frame client are gone, their slots free.
    assert_eq!(server.active_clients(), 1);
    let mut next = Client::connect(&server.url(), None).unwrap();
    assert!(next.infer(&obs[0], Some(1)).is_ok());
    // The live one is still served.
    live.send(with(&p, "prompt", Some(Value::from("insert the plug"))))
        .unwrap();
    let reply = loop {
        match live.read() {
            Ok(Message::Binary(b)) => break b,
            Ok(_) | Err(tungstenite::Error::Io(_)) => continue,
            Err(e) => panic!("{e}"),
        }
    };
    assert!(!reply.is_empty());
    drop(silent);
}

/// This process's resident memory (kB, Linux `/proc/self/status`), None elsewhere.
fn resident_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

#[test]
fn a_flood_of_bad_requests_leaves_the_server_serving_with_its_memory_flat() {
    let server = serve(ServeConfig {
        max_message_bytes: 64 << 10,
        ..Default::default()
    });
    let p = policy();
    let obs = episode(&p, 2, 1);
    let mut steady = Client::connect(&server.url(), None).unwrap();
    steady.infer(&obs[0], Some(1)).unwrap();
    let bad = [
        Message::binary(vec![0xc1, 0x00, 0x01]),
        with(&p, "observation/state", None),
        Message::binary(vec![0u8; 100 << 10]),
        Message::text("{}"),
    ];
    let flood = |n: usize| {
        for i in 0..n {
            let (text, code) = refused(&server.url(), bad[i % bad.len()].clone());
            assert!(!text.is_empty());
            assert_eq!(code, Some(CloseCode::Error));
        }
    };
    // Warm up (thread stacks, allocator arenas), then measure a flood ten times as long.
    flood(40);
    let before = resident_kb();
    flood(400);
    let after = resident_kb();
    // Served throughout, with the same answers as in-process.
    assert_eq!(
        steady.infer(&obs[1], Some(2)).unwrap(),
        p.predict(&obs[1], 2).unwrap()
    );
    if let (Some(b), Some(a)) = (before, after) {
        assert!(
            a < b + 32 * 1024,
            "resident memory grew from {b} kB to {a} kB over 400 bad requests"
        );
    }
}

/// One request head mutated the way a broken or hostile client would: bytes flipped or set,
/// cut short, junk or a huge header inserted, line ends lost.
fn mutate_head(rng: &mut ChaCha8Rng, base: &[u8]) -> Vec<u8> {
    let mut b = base.to_vec();
    match rng.random_range(0..6) {
        0 => {
            for _ in 0..rng.random_range(1..6) {
                let i = rng.random_range(0..b.len());
                b[i] ^= 1 << rng.random_range(0..8);
            }
        }
        1 => b.truncate(rng.random_range(0..b.len())),
        2 => {
            let i = rng.random_range(0..b.len());
            let junk: Vec<u8> = (0..rng.random_range(1..64)).map(|_| rng.random()).collect();
            b.splice(i..i, junk);
        }
        3 => {
            // A header line longer than any head the server reads.
            let at = b.windows(2).position(|w| w == b"\r\n").map_or(0, |i| i + 2);
            let mut line = b"X-Pad: ".to_vec();
            line.extend(std::iter::repeat_n(b'a', rng.random_range(1..40_000)));
            line.extend(b"\r\n");
            b.splice(at..at, line);
        }
        4 => b.retain(|&c| c != b'\r'),
        _ => {
            let i = rng.random_range(0..b.len());
            b[i] = [0, 0xff, b' ', b':', b'\n'][rng.random_range(0..5)];
        }
    }
    b
}

/// What the server did with one connection's bytes: the first line it answered (empty if it
/// closed without a word), or `None` if it held the connection past `within`.
fn answer_to(
    addr: std::net::SocketAddr,
    bytes: &[u8],
    within: std::time::Duration,
) -> Option<String> {
    let mut s = TcpStream::connect(addr).unwrap();
    // The server may close before reading everything: a failed write is an answer too.
    let _ = s.write_all(bytes);
    let _ = s.shutdown(std::net::Shutdown::Write);
    let got = read_until_closed(&mut s, within)?;
    let end = got
        .windows(2)
        .position(|w| w == b"\r\n")
        .unwrap_or(got.len());
    Some(String::from_utf8_lossy(&got[..end]).into_owned())
}

/// Seeded mutations of the handshake corpus (the `handshake` fuzz target's inputs), sixteen
/// connections at a time: each is answered or closed within its deadline, never held, while a
/// connected client is served throughout; afterwards no handshake and no slot is left taken.
#[test]
fn mutated_handshakes_are_answered_or_closed_and_disturb_no_one() {
    let ms = std::time::Duration::from_millis;
    let server = serve(ServeConfig {
        api_key: Some("s3cret".into()),
        handshake_timeout: ms(250),
        ..Default::default()
    });
    let p = policy();
    let obs = episode(&p, 5, 2);
    let mut honest = Client::connect(&server.url(), Some("s3cret")).unwrap();
    let corpus: Vec<Vec<u8>> = common::fuzz_corpus("handshake")
        .into_iter()
        .map(|(_, b)| b)
        .collect();
    assert!(corpus.len() >= 4, "the handshake corpus is missing files");
    // The corpus itself: an upgrade without the key is refused, with it accepted, the health
    // check answered.
    let firsts: Vec<Option<String>> = corpus
        .iter()
        .map(|b| answer_to(server.addr(), b, ms(3000)))
        .collect();
    let seen = |code: &str| firsts.iter().flatten().any(|l| l.contains(code));
    assert!(
        seen(" 101 ") && seen(" 401 ") && seen(" 200 "),
        "{firsts:?}"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let inputs: Vec<Vec<u8>> = (0..320)
        .map(|i| mutate_head(&mut rng, &corpus[i % corpus.len()]))
        .collect();
    let addr = server.addr();
    let outcomes: Vec<Option<String>> = std::thread::scope(|scope| {
        let workers: Vec<_> = inputs
            .chunks(20)
            .map(|part| {
                scope.spawn(move || {
                    part.iter()
                        .map(|b| answer_to(addr, b, ms(3000)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        // The connected client is served while they come.
        while !workers.iter().all(|w| w.is_finished()) {
            assert_eq!(
                honest.infer(&obs[1], Some(2)).unwrap(),
                p.predict(&obs[1], 2).unwrap()
            );
        }
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap())
            .collect()
    });
    let held: Vec<usize> = (0..outcomes.len())
        .filter(|&i| outcomes[i].is_none())
        .collect();
    assert!(
        held.is_empty(),
        "connections held past their deadline: {held:?}"
    );
    let answered = outcomes
        .iter()
        .flatten()
        .filter(|l| l.starts_with("HTTP/1.1 "))
        .count();
    assert!(
        answered > 30,
        "only {answered} of 320 got an HTTP answer: {outcomes:?}"
    );
    assert_eq!(
        honest.infer(&obs[1], Some(2)).unwrap(),
        p.predict(&obs[1], 2).unwrap()
    );
    let t = std::time::Instant::now();
    while (server.handshaking() > 0 || server.active_clients() > 1) && t.elapsed() < ms(3000) {
        std::thread::sleep(ms(20));
    }
    assert_eq!(server.handshaking(), 0, "handshakes left counted in");
    assert_eq!(server.active_clients(), 1, "slots left taken");
    assert!(http_get(server.addr(), "/healthz", "").contains("200 OK"));
}

#[test]
fn the_action_frame_is_told_to_clients_and_a_bad_one_refused() {
    use fact_core::ActionFrame;
    let server = serve(ServeConfig {
        action_frame: ActionFrame::Reference,
        ..Default::default()
    });
    let client = Client::connect(&server.url(), None).unwrap();
    let Value::Map(meta) = client.metadata() else {
        panic!("metadata is not a map")
    };
    assert_eq!(
        wire::get(meta, "action_frame"),
        Some(&Value::from("reference"))
    );
    let space = wire::get(meta, "action_space")
        .and_then(Value::as_str)
        .unwrap();
    assert!(space.contains("commanded reference"), "{space}");
    // What a client reads back parses to the frame; a name that is no frame is refused where
    // a string enters (the frame is typed from the checkpoint to the metadata).
    let told = wire::get(meta, "action_frame")
        .and_then(Value::as_str)
        .unwrap();
    assert_eq!(told.parse::<ActionFrame>().unwrap(), ActionFrame::Reference);
    let e = "target".parse::<ActionFrame>().unwrap_err().to_string();
    assert!(e.contains("action_frame") && e.contains("target"), "{e}");
}
