//! `fact bench --protocol configs/smoke.toml` end to end: every stage runs, the report has the
//! paper's structure, a killed bench resumes to the same numbers, shards merge to the same
//! report. Structure, not numbers: the smoke protocol trains for a few steps.

mod common;
use common::{fact, is_png};

use std::path::Path;

fn smoke() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs/smoke.toml")
        .display()
        .to_string()
}

fn bench(out: &Path, extra: &[&str]) -> String {
    let p = smoke();
    let mut args = vec!["bench", "--protocol", &p, "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let (ok, stdout, err) = fact(&args);
    assert!(ok, "{err}");
    stdout
}

/// `fact bench` of another protocol file into `out`: (ok, stdout, stderr).
fn bench_of(protocol: &Path, out: &Path) -> (bool, String, String) {
    fact(&[
        "bench",
        "--protocol",
        protocol.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}

fn tables(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("report/report.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["tables"].clone()
}

#[test]
fn smoke_protocol_runs_every_stage_resumes_and_shards() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    let out = bench(&a, &[]);
    assert!(
        out.contains("### main") && out.contains("| pi0.5 + LN |"),
        "{out}"
    );
    // Every stage left its output.
    for f in [
        "data/plug/meta/info.json",
        "base/pi05/checkpoint.safetensors",
        "base/pi0/checkpoint.safetensors",
        "runs/fact/plug/checkpoint.safetensors",
        "runs/fact_noise/plug/eval/rollouts.jsonl",
        "runs/pi0/plug/eval/summary.json",
        "provenance.jsonl",
    ] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    // The report: the tables the paper's way, CSV and JSON, the plots.
    let md = std::fs::read_to_string(a.join("report/README.md")).unwrap();
    assert!(
        md.contains("| Method | plug SR [%] | p | All [%] |"),
        "{md}"
    );
    assert!(md.contains("**one-sided**"), "{md}");
    assert!(
        md.contains("6 of 6 (method, task) evaluations finished"),
        "{md}"
    );
    assert!(
        md.contains("bench --protocol") && md.contains("built at commit"),
        "{md}"
    );
    // Provenance names the commit the binary was built from, and the checkout it ran in.
    let prov = std::fs::read_to_string(a.join("provenance.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(prov.lines().next().unwrap()).unwrap();
    let built = fact_bench::BUILD_COMMIT;
    if !built.is_empty() {
        assert_eq!(first["commit"], built, "{prov}");
    }
    assert!(first["checkout"].is_string(), "{prov}");
    let csv = std::fs::read_to_string(a.join("report/tables/main.csv")).unwrap();
    assert!(csv.starts_with("method,label,task,successes,rollouts,rate,ci95_low"));
    assert_eq!(csv.lines().count(), 4, "{csv}");
    // pi0.5 is the baseline: no p-value of its own; the others have both.
    let t = tables(&a);
    assert_eq!(t.as_array().unwrap().len(), 4);
    assert_eq!(t[0]["name"], "main");
    assert!(t[0]["rows"][0]["cells"][0]["p_one_sided"].is_null());
    assert!(
        t[0]["rows"][1]["cells"][0]["p_one_sided"]
            .as_f64()
            .is_some()
    );
    assert!(
        t[0]["rows"][1]["cells"][0]["p_two_sided"]
            .as_f64()
            .is_some()
    );
    assert_eq!(t[0]["rows"][2]["cells"][0]["rollouts"], 2);
    let results = std::fs::read_to_string(a.join("report/results.csv")).unwrap();
    assert_eq!(results.lines().count(), 7, "{results}");
    for png in ["schedules", "success", "sweep", "failures", "forces"] {
        assert!(is_png(&a.join(format!("report/{png}.png"))), "{png}.png");
    }
    // The paper's numbers added to a table: the folder's results stand (nothing reruns), the
    // report prints them in brackets; a changed experiment is refused.
    let text = std::fs::read_to_string(smoke()).unwrap();
    let shown = dir.path().join("shown.toml");
    std::fs::write(
        &shown,
        text.replacen(
            "baseline = \"pi05\"",
            "baseline = \"pi05\"\npaper = { pi05 = [12.5] }",
            1,
        ),
    )
    .unwrap();
    let log = a.join("runs/fact/plug/eval/rollouts.jsonl");
    let before = std::fs::read(&log).unwrap();
    let (ok, out, err) = bench_of(&shown, &a);
    assert!(ok, "{err}");
    let pi05 = out.lines().find(|l| l.starts_with("| pi0.5 |")).unwrap();
    assert!(pi05.contains(" (12.5) |"), "{out}");
    assert!(
        out.contains("In brackets: the paper's success rate"),
        "{out}"
    );
    let csv = std::fs::read_to_string(a.join("report/tables/main.csv")).unwrap();
    assert!(
        csv.lines().next().unwrap().ends_with(",paper_rate"),
        "{csv}"
    );
    assert!(csv.lines().nth(1).unwrap().ends_with(",0.1250"), "{csv}");
    assert_eq!(tables(&a)[0]["rows"][0]["cells"][0]["paper_rate"], 0.125);
    assert_eq!(std::fs::read(&log).unwrap(), before, "rollouts rerun");
    let changed = dir.path().join("changed.toml");
    std::fs::write(&changed, text.replacen("rollouts = 2", "rollouts = 3", 1)).unwrap();
    let (ok, _, err) = bench_of(&changed, &a);
    assert!(!ok && err.contains("different protocol"), "{err}");
    // The diagnosis reads a rollout log and a dataset, beside their labels.
    let (ok, out, err) = fact(&[
        "diagnose",
        a.join("runs/pi05/plug/eval").to_str().unwrap(),
        "--each",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("2 episodes") && out.contains("rollout 0 (seed 1000000)"),
        "{out}"
    );
    assert!(
        out.contains("agreement with the simulator's labels"),
        "{out}"
    );
    let (ok, out, err) = fact(&["diagnose", a.join("data/plug").to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 2);
    // The smoke protocol's 3 s limit cuts the demonstrations short: labelled failures.
    let failures = v["failures"].as_array().unwrap();
    assert_eq!(
        v["successes"].as_u64().unwrap() as usize + failures.len(),
        2
    );
    assert!(!failures.is_empty());
    for f in failures {
        assert!(f["label"].is_string() && f["diagnosis"].is_string(), "{f}");
    }
    let (ok, _, err) = fact(&["diagnose", dir.path().to_str().unwrap()]);
    assert!(!ok && err.contains("neither a rollout log"), "{err}");
    // A kill in the middle of an evaluation: its summary gone, its log torn. The bench
    // resumes, reruns only what is missing, and arrives at the same numbers.
    let eval = a.join("runs/fact/plug/eval");
    std::fs::remove_file(eval.join("summary.json")).unwrap();
    let log = std::fs::read_to_string(eval.join("rollouts.jsonl")).unwrap();
    let first = log.lines().next().unwrap();
    std::fs::write(
        eval.join("rollouts.jsonl"),
        format!("{first}\n{}", &first[..20]),
    )
    .unwrap();
    let base = a.join("base/pi05/checkpoint.safetensors");
    let before = std::fs::metadata(&base).unwrap().modified().unwrap();
    bench(&a, &[]);
    assert_eq!(
        std::fs::metadata(&base).unwrap().modified().unwrap(),
        before,
        "base retrained"
    );
    assert_eq!(tables(&a), t);
    assert_eq!(
        std::fs::read_to_string(eval.join("rollouts.jsonl")).unwrap(),
        log
    );
    // Two shards and a merge give the same tables; --only keeps one table's jobs.
    let (s0, s1, m) = (
        dir.path().join("s0"),
        dir.path().join("s1"),
        dir.path().join("m"),
    );
    bench(&s0, &["--shard", "0/2"]);
    bench(&s1, &["--shard", "1/2"]);
    let (ok, _, err) = fact(&[
        "report",
        "merge",
        "--out",
        m.to_str().unwrap(),
        s0.to_str().unwrap(),
        s1.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert_eq!(tables(&m), t);
    let o = dir.path().join("o");
    let out = bench(&o, &["--only", "pi0"]);
    assert!(out.contains("1 jobs run"), "{out}");
    assert!(!o.join("base/pi05").exists());
    // Bad input is named.
    let (ok, _, err) = fact(&[
        "bench",
        "--protocol",
        &smoke(),
        "--out",
        o.to_str().unwrap(),
        "--only",
        "nope",
    ]);
    assert!(!ok && err.contains("nope") && err.contains("main"), "{err}");
    let (ok, _, err) = fact(&["bench", "--protocol", &smoke(), "--shard", "2/2"]);
    assert!(!ok && err.contains("2/2"), "{err}");
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(smoke())
        .unwrap()
        .replace("methods = [\"pi0\"]", "methods = [\"pi9\"]");
    std::fs::write(&bad, text).unwrap();
    let (ok, _, err) = fact(&["bench", "--protocol", bad.to_str().unwrap()]);
    assert!(
        !ok && err.contains("pi9") && err.contains("bad.toml"),
        "{err}"
    );
}
