//! The real `openpi-client` package from PyPI, unchanged, against fact's server: it connects
//! with an API key, reads the metadata, sends numpy observations and gets float32 actions of the
//! advertised shape, equal to the in-process policy's, and a named error for a bad request.
//!
//! The virtual environment is made once under the target folder (pinned versions from
//! `tests/openpi/requirements.txt`, from PyPI) and reused.

use std::path::{Path, PathBuf};
use std::process::Command;

use fact_core::{ForceWindow, HISTORY_LEN, Image, Observation};
use fact_serve::{ServeConfig, Server};

mod common;

/// The environment's python. The tests of this file run in parallel threads: the first to
/// arrive builds the environment while the others wait (two builders at once would each remove
/// and refill the other's half-made folder).
fn venv() -> PathBuf {
    static VENV: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    VENV.get_or_init(make_venv).clone()
}

fn make_venv() -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("openpi-venv");
    let python = dir.join("bin/python");
    let ready = python.exists()
        && Command::new(&python)
            .args(["-c", "from openpi_client import websocket_client_policy"])
            .status()
            .is_ok_and(|s| s.success());
    if !ready {
        let _ = std::fs::remove_dir_all(&dir);
        let made = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&dir)
            .status()
            .expect("python3 must be installed to run the openpi-client test");
        assert!(made.success(), "python3 -m venv {} failed", dir.display());
        let req = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/openpi/requirements.txt");
        let pip = Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "-r",
            ])
            .arg(&req)
            .status()
            .expect("running pip");
        assert!(pip.success(), "pip install -r {} failed", req.display());
    }
    python
}

/// Run `tests/openpi/check.py` against the server at `url` (API key `k3y`); the actions of
/// its first request.
fn check(python: &Path, url: &str) -> Vec<f32> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/openpi/check.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(url)
        .arg("k3y")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "check.py failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let reply: serde_json::Value =
        serde_json::from_slice(out.stdout.trim_ascii()).expect("check.py prints JSON");
    reply["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| {
            row.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
        })
        .collect()
}

#[test]
fn the_pypi_openpi_client_drives_the_server_unchanged() {
    let python = venv();
    let local = common::policy();
    let server = Server::bind(
        "127.0.0.1:0",
        common::policy(),
        ServeConfig {
            api_key: Some("k3y".into()),
            ..Default::default()
        },
    )
    .unwrap()
    .spawn();
    let remote = check(&python, &server.url());
    // The same observation in-process: black 224 x 224 images, zero state and force.
    let c = local.config();
    let obs = Observation {
        images: vec![Image::black(224, 224); c.vision.cameras],
        state: vec![0.0; c.state_dim],
        wrench: ForceWindow::zeros(),
        history: vec![ForceWindow::zeros(); HISTORY_LEN],
        instruction: "insert the plug".into(),
    };
    assert_eq!(remote, local.predict(&obs, 7).unwrap().data);
}

/// The real pi0.5 (the tiny LeRobot checkpoint of fact-policy's parity tests) with FACT on
/// top, its force weights moved off zero so the F/T stream matters, served to the same
/// unchanged client: the first chunk equals the in-process policy's.
#[test]
fn the_pypi_openpi_client_drives_a_served_pi05_with_fact() {
    use fact_nn::params::{param_values, set_param_values};
    use fact_policy::ForceConfig;
    use fact_policy::pi::{PiPolicy, PiProcessor, load_pi, policy::prefix_len};
    let python = venv();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fact-policy/tests/fixtures/lerobot_pi05_tiny");
    let dev = fact_nn::device(fact_nn::DeviceKind::Flex, false);
    let ck = load_pi(&dir, &dev).unwrap();
    let processor = PiProcessor::load(&dir).unwrap();
    let mut meta = PiPolicy::load(&dir, &dev).unwrap().meta().clone();
    meta.force = ForceConfig {
        method: "fact".parse().unwrap(),
        noise: false,
    };
    let n = prefix_len(&ck.config, meta.cameras.len(), &processor);
    let mut model = ck.model.with_force(&ck.config, &meta.force, n, 3).unwrap();
    let force = model.force.take().unwrap();
    let moved: Vec<Vec<f32>> = param_values(&force)
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            v.into_iter()
                .enumerate()
                .map(|(k, x)| x + 0.1 * (((i * 31 + k * 7) % 13) as f32 / 6.0 - 1.0))
                .collect()
        })
        .collect();
    model.force = Some(set_param_values(force, &moved));
    let local = PiPolicy::new(ck.config, model, processor, meta, &dir, &dev).unwrap();
    let server = Server::bind(
        "127.0.0.1:0",
        local.clone(),
        ServeConfig {
            api_key: Some("k3y".into()),
            keys: fact_serve::ObservationKeys {
                images: local.meta().cameras.clone(),
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap()
    .spawn();
    let remote = check(&python, &server.url());
    let obs = Observation {
        images: vec![Image::black(224, 224); 2],
        state: vec![0.0; 8],
        wrench: ForceWindow::zeros(),
        history: vec![ForceWindow::zeros(); HISTORY_LEN],
        instruction: "insert the plug".into(),
    };
    assert_eq!(remote, local.predict(&obs, 7).unwrap().data);
    assert_eq!(remote.len(), local.config().chunk * 7);
}
