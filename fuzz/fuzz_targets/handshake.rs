//! Any bytes as what a client sends on connecting (`cargo fuzz run handshake`, seed corpus in
//! corpus/handshake): the server, on the loopback address, answers or closes the connection
//! within its handshake deadline, never holds it, never dies, and still answers its health
//! check afterwards.
#![no_main]

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use fact_serve::{ServeConfig, Server, ServerHandle};
use libfuzzer_sys::fuzz_target;

const DEADLINE: Duration = Duration::from_millis(200);

fn server() -> &'static ServerHandle {
    static SERVER: OnceLock<ServerHandle> = OnceLock::new();
    SERVER.get_or_init(|| {
        let policy = fact_fuzz::tiny_policy();
        let config = ServeConfig {
            api_key: Some("s3cret".into()),
            handshake_timeout: DEADLINE,
            ..Default::default()
        };
        Server::bind("127.0.0.1:0", policy, config)
            .expect("bind the loopback address")
            .spawn()
    })
}

/// Send `bytes`, half-close, and read until the server closes; whether it did within `within`.
fn closed_within(addr: SocketAddr, bytes: &[u8], within: Duration) -> bool {
    let mut s = TcpStream::connect(addr).expect("the server accepts");
    let _ = s.write_all(bytes);
    let _ = s.shutdown(Shutdown::Write);
    let _ = s.set_read_timeout(Some(Duration::from_millis(20)));
    let t = Instant::now();
    let mut buf = [0u8; 4096];
    while t.elapsed() < within {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return true,
        }
    }
    false
}

fuzz_target!(|data: &[u8]| {
    let server = server();
    assert!(
        closed_within(server.addr(), data, DEADLINE * 10),
        "the server held a connection past its handshake deadline"
    );
    assert!(closed_within(
        server.addr(),
        b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n",
        DEADLINE * 10
    ));
});
