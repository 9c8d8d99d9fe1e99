//! `fact serve` and `fact run`: an episode driven over the websocket ends exactly as the
//! in-process one of the same seed; the real-time runner drives the simulator; the server
//! answers its health check.

use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Child, Command, Stdio};

mod common;
use common::fact;

struct Serving(Child);

impl Drop for Serving {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start `fact serve` on a free port; returns the child and its address.
fn serve(checkpoint: &str) -> (Serving, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_fact"))
        .args([
            "serve",
            "--checkpoint",
            checkpoint,
            "--host",
            "127.0.0.1",
            "--port",
            "0",
        ])
        .env("RUST_LOG", "warn")
        .stderr(Stdio::piped())
        .spawn()
        .expect("fact serve starts");
    let stderr = child.stderr.take().unwrap();
    let mut lines = BufReader::new(stderr).lines();
    let addr = loop {
        let line = lines
            .next()
            .expect("fact serve printed its address")
            .unwrap();
        if let Some(rest) = line.split("on ws://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    // Keep draining its stderr so that it never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    (Serving(child), addr)
}

#[test]
fn a_remote_episode_ends_as_the_in_process_one_and_the_runner_drives_the_sim() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("fact.toml");
    std::fs::write(
        &cfg,
        "steps = 3\nbatch_size = 4\ncheckpoint_every = 100\ndiag_every = 0\nstats_samples = 32\n\
         [policy]\nhorizon = 4\nstate_dim = 14\nimage_size = 16\ncnn_channels = [4, 8]\n\
         image_grid = 2\nvocab_size = 64\nmax_text_tokens = 6\nd_backbone = 16\nd_expert = 16\n\
         layers = 2\nheads = 2\nkv_heads = 2\nhead_dim = 8\nmlp_backbone = 32\nmlp_expert = 32\n\
         sample_steps = 3\n[policy.force]\nnoise = false\n[policy.force.method.fact]\n\
         [source]\nkind = \"synthetic\"\nsamples = 32\nseed = 3\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    let (ok, _, err) = fact(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let ck = run.join("checkpoint.safetensors");
    let ck = ck.to_str().unwrap();
    let episode = [
        "--task",
        "button",
        "--seed",
        "1000003",
        "--timeout",
        "2",
        "--json",
    ];
    let (ok, local, err) = fact(&[&["run", "--checkpoint", ck][..], &episode[..]].concat());
    assert!(ok, "{err}");
    let (_server, addr) = serve(ck);
    let url = format!("ws://{addr}");
    let (ok, remote, err) = fact(&[&["run", "--server", url.as_str()][..], &episode[..]].concat());
    assert!(ok, "{err}");
    let (l, r): (serde_json::Value, serde_json::Value) = (
        serde_json::from_str(&local).unwrap(),
        serde_json::from_str(&remote).unwrap(),
    );
    assert!(l["calls"].as_u64().unwrap() >= 3, "{l}");
    assert_eq!(l, r, "remote and in-process episodes differ");

    // A step-by-step trace: one row per step, the chunk structure visible, the episode unchanged.
    let trace = dir.path().join("trace.csv");
    let (ok, traced, err) = fact(
        &[
            &[
                "run",
                "--checkpoint",
                ck,
                "--trace",
                trace.to_str().unwrap(),
            ][..],
            &episode[..],
            &["--execute", "3"][..],
        ]
        .concat(),
    );
    assert!(ok, "{err}");
    let traced: serde_json::Value = serde_json::from_str(&traced).unwrap();
    let text = std::fs::read_to_string(&trace).unwrap();
    let mut lines = text.lines();
    assert!(lines.next().unwrap().starts_with("step,time,call,h,dx_mm"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len() as u64, traced["steps"].as_u64().unwrap());
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r[0] as usize, i + 1);
        assert_eq!((r[2] as usize, r[3] as usize), (i / 3, i % 3), "row {i}");
    }
    let (ok, untraced, err) = fact(
        &[
            &["run", "--checkpoint", ck][..],
            &episode[..],
            &["--execute", "3"][..],
        ]
        .concat(),
    );
    assert!(ok, "{err}");
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&untraced).unwrap(),
        traced
    );

    // The real-time runner, remote policy, simulated robot.
    let (ok, out, err) = fact(&[
        "run",
        "--server",
        &url,
        "--task",
        "button",
        "--timeout",
        "1.5",
        "--realtime",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rep: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(rep["ticks"].as_u64().unwrap() > 500, "{rep}");
    assert!(rep["chunks_used"].as_u64().unwrap() >= 1, "{rep}");
    assert!(rep["actions"].as_u64().unwrap() >= 1, "{rep}");
    assert!(rep["jitter_us"]["n"].as_u64().unwrap() > 500, "{rep}");

    // Health check.
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut health = String::new();
    s.read_to_string(&mut health).unwrap();
    assert!(
        health.starts_with("HTTP/1.1 200") && health.ends_with("OK\n"),
        "{health}"
    );

    // Bad use is named.
    let (ok, _, err) = fact(&["run", "--task", "button"]);
    assert!(!ok && err.contains("--server"), "{err}");
    let (ok, _, err) = fact(&["run", "--server", "ws://127.0.0.1:1", "--task", "button"]);
    assert!(!ok && err.contains("ws://127.0.0.1:1"), "{err}");
}

/// The README's path for the real pi0.5: post-train a LeRobot checkpoint folder (the tiny
/// parity fixture standing in for `lerobot/pi05_base`) with FACT and LoRA on a LeRobot
/// dataset, read back what was written, serve it and drive an episode with it.
#[test]
fn train_post_trains_a_lerobot_pi05_folder_and_writes_a_servable_one() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let d = data.to_str().unwrap();
    let (ok, _, err) = fact(&["collect", "--task", "key", "--episodes", "2", "--out", d]);
    assert!(ok, "{err}");
    let config = tmp.path().join("post.toml");
    std::fs::write(
        &config,
        format!(
            "steps = 4\nbatch_size = 2\nlog_every = 1\n[policy.force.method.fact]\n\
             [schedule]\nkind = \"logit_normal\"\nm = 1.5\ns = 1.0\n\
             [source]\nkind = \"lerobot\"\npaths = [\"{d}\"]\n"
        ),
    )
    .unwrap();
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fact-policy/tests/fixtures/lerobot_pi05_tiny");
    let run = tmp.path().join("run");
    let args = [
        "train",
        "--config",
        config.to_str().unwrap(),
        "--init",
        base.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ];
    let (ok, _, err) = fact(&args);
    assert!(!ok && err.contains("--lora"), "LoRA is asked for: {err}");
    let (ok, out, err) = fact(&[&args[..], &["--lora", "4"]].concat());
    assert!(ok, "{err}");
    assert!(out.contains("fact serve --checkpoint"), "{out}");
    let policy = run.join("policy");
    let (ok, out, err) = fact(&["model", "info", "--checkpoint", policy.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains(
            "post-trained by fact: cameras observation.images.exterior, observation.images.wrist, \
             state 14, actions 7, force fact"
        ),
        "{out}"
    );
    assert!(out.contains("states of 14 (Quantiles)"), "{out}");
    // A second run in the same folder is refused without --resume or --overwrite.
    let (ok, _, err) = fact(&[&args[..], &["--lora", "4"]].concat());
    assert!(!ok && err.contains("--resume"), "{err}");

    // Served, it drives a simulated episode over the websocket (the cameras rendered at the
    // training data's 64 px; the model resizes them to its own).
    let (_server, addr) = serve(policy.to_str().unwrap());
    let url = format!("ws://{addr}");
    let (ok, out, err) = fact(&[
        "run",
        "--server",
        &url,
        "--task",
        "key",
        "--timeout",
        "1",
        "--image-size",
        "64",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["calls"].as_u64().unwrap() >= 1, "{v}");
    // In process, the same episode ends as it did through the server.
    let (ok, local, err) = fact(&[
        "run",
        "--checkpoint",
        policy.to_str().unwrap(),
        "--task",
        "key",
        "--timeout",
        "1",
        "--json",
    ]);
    assert!(ok, "{err}");
    let l: serde_json::Value = serde_json::from_str(&local).unwrap();
    assert_eq!(l, v, "in-process and served episodes differ");
    let out_dir = tmp.path().join("eval");
    let (ok, out, err) = fact(&[
        "eval",
        "--checkpoint",
        policy.to_str().unwrap(),
        "--task",
        "key",
        "--rollouts",
        "2",
        "--timeout",
        "1",
        "--out",
        out_dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let s: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(s["rollouts"], 2, "{s}");

    // One chunk for a saved observation, from a given initial noise (what
    // bench/lerobot/check_export.py hands LeRobot too): the same twice, a wrong length named.
    let obs = fact_core::Observation {
        images: vec![fact_core::Image::black(48, 80); 2],
        state: vec![0.1; 14],
        wrench: fact_core::ForceWindow::zeros(),
        history: vec![fact_core::ForceWindow::zeros(); fact_core::HISTORY_LEN],
        instruction: "insert the key".into(),
    };
    let obs_path = tmp.path().join("obs.json");
    std::fs::write(&obs_path, serde_json::to_string(&obs).unwrap()).unwrap();
    let noise_path = tmp.path().join("noise.json");
    let noise: Vec<f32> = (0..10 * 32)
        .map(|i| ((i % 11) as f32 - 5.0) / 5.0)
        .collect();
    std::fs::write(&noise_path, serde_json::to_string(&noise).unwrap()).unwrap();
    let sample = [
        "sample",
        "--checkpoint",
        policy.to_str().unwrap(),
        "--observation",
        obs_path.to_str().unwrap(),
        "--noise",
        noise_path.to_str().unwrap(),
        "--json",
    ];
    let (ok, first, err) = fact(&sample);
    assert!(ok, "{err}");
    let chunk: serde_json::Value = serde_json::from_str(&first).unwrap();
    assert_eq!(
        (chunk["horizon"].as_u64(), chunk["action_dim"].as_u64()),
        (Some(10), Some(7))
    );
    assert_eq!(fact(&sample).1, first);
    std::fs::write(&noise_path, "[0.5, 1.0]").unwrap();
    let (ok, _, err) = fact(&sample);
    assert!(
        !ok && err.contains("noise") && err.contains("10 x 32"),
        "{err}"
    );
}
