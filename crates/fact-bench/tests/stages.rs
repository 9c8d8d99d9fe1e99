//! The library's protocol runner and report, without the command line: a report rendered from
//! fixed summaries says exactly their numbers; a tiny protocol runs every stage, and a second
//! run reuses each stage's output and redoes only what was removed.

use std::path::Path;

use fact_bench::protocol::{Layout, Protocol, RunOptions};
use fact_core::TaskId;
use fact_eval::{
    DiagnoseConfig, ForceTrace, RolloutRecord, Summary, fisher_one_sided, fisher_power,
    rollouts_for_power,
};

/// Two methods on one task, a table comparing them; the training sizes of the smoke protocol.
fn protocol_text() -> String {
    let smoke = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/smoke.toml"),
    )
    .unwrap();
    // The smoke protocol's sizes (everything before its first method), two methods, one table.
    let sizes = &smoke[..smoke.find("[[method]]").unwrap()];
    format!(
        "{sizes}
[[method]]
name = \"pi05\"
label = \"pi0.5\"
schedule = \"beta\"

[[method]]
name = \"fact\"
label = \"FACT\"
schedule = \"ln\"
force = \"fact\"

[[table]]
name = \"main\"
title = \"FACT against pi0.5\"
methods = [\"pi05\", \"fact\"]
baseline = \"pi05\"
"
    )
}

fn record(index: usize, success: bool) -> RolloutRecord {
    RolloutRecord {
        index,
        seed: 1_000_000 + index as u64,
        task: TaskId::Plug,
        success,
        failure: (!success).then(|| "precision".to_string()),
        duration: 10.0,
        peak_force: 3.0,
        contact_onset: Some(2.0),
        steps: 150,
        calls: 19,
        closest_mm: Some(if success { 0.0 } else { 2.5 }),
        object_xy: None,
        trace: ForceTrace::new(),
    }
}

fn summary(successes: usize, rollouts: usize) -> Summary {
    let records: Vec<RolloutRecord> = (0..rollouts).map(|i| record(i, i < successes)).collect();
    Summary::new(TaskId::Plug, &records, &DiagnoseConfig::default())
}

#[test]
fn a_report_from_fixed_summaries_states_their_rates_and_fishers_p() {
    let dir = tempfile::tempdir().unwrap();
    // The smoke sizes evaluate 2 rollouts: these summaries have 2, 0 and 2 successes.
    let text = protocol_text();
    let p = Protocol::from_toml(&text).unwrap();
    assert_eq!(p.rollouts, 2);
    let layout = Layout(dir.path().to_path_buf());
    std::fs::write(layout.protocol(), &text).unwrap();
    let (base, fact) = (summary(0, 2), summary(2, 2));
    for (m, s) in [("pi05", &base), ("fact", &fact)] {
        let e = layout.eval(m, TaskId::Plug);
        std::fs::create_dir_all(&e).unwrap();
        std::fs::write(e.join("summary.json"), serde_json::to_string(s).unwrap()).unwrap();
    }
    let md_path = fact_bench::report::render(dir.path()).unwrap();
    let md = std::fs::read_to_string(md_path).unwrap();
    let p_one = fisher_one_sided(fact.counts(), base.counts());
    let row = format!(
        "| FACT | 100.0 | {} | 100.0 |",
        fact_bench::report::fmt_p(p_one)
    );
    assert!(md.contains(&row), "no row {row:?} in\n{md}");
    assert!(md.contains("| pi0.5 | 0.0 | -- | 0.0 |"), "{md}");
    // Under the table: how often a rerun of 2 rollouts each would reach p < .05 at these rates
    // (2 of 2 against 0 of 2 has p = 1/6: never), and the rollouts 80 % would take.
    assert_eq!(fisher_power(1.0, 2, 0.0, 2, 0.05), 0.0);
    let (need, _) = rollouts_for_power(1.0, 0.0, 0.8, 0.05, 5_000).unwrap();
    let power = format!("FACT on plug: 0 %, 80 % at {need} each.");
    assert!(md.contains(&power), "no {power:?} in\n{md}");
    assert!(
        md.contains("2 of 2 (method, task) evaluations finished"),
        "{md}"
    );
    // A summary of another size than the protocol's is not a result of it.
    std::fs::write(
        layout.eval("fact", TaskId::Plug).join("summary.json"),
        serde_json::to_string(&summary(3, 3)).unwrap(),
    )
    .unwrap();
    let md = std::fs::read_to_string(fact_bench::report::render(dir.path()).unwrap()).unwrap();
    assert!(md.contains("| FACT | (not run) |"), "{md}");
}

fn modified(path: &Path) -> std::time::SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn a_protocol_runs_every_stage_and_a_rerun_redoes_only_what_was_removed() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let text = protocol_text();
    let p = Protocol::from_toml(&text).unwrap();
    let opt = RunOptions {
        only: Vec::new(),
        shard: (0, 1),
        workers: 1,
        device: fact_nn::DeviceKind::Flex,
    };
    let jobs = fact_bench::protocol::run(&p, &text, &out, &opt).unwrap();
    assert_eq!(jobs.len(), 2);
    let layout = Layout(out.clone());
    let base = layout
        .base(fact_policy::Variant::Pi05)
        .join("checkpoint.safetensors");
    let post = layout
        .run("fact", TaskId::Plug)
        .join("checkpoint.safetensors");
    let evals: Vec<_> = ["pi05", "fact"]
        .iter()
        .map(|m| layout.eval(m, TaskId::Plug))
        .collect();
    for f in [&base, &post] {
        assert!(f.is_file(), "{} missing", f.display());
    }
    let first: Vec<String> = evals
        .iter()
        .map(|e| std::fs::read_to_string(e.join("summary.json")).unwrap())
        .collect();
    let (base_t, post_t) = (modified(&base), modified(&post));
    // Every stage that ran logged its wall time; the breakdown sums them by stage.
    let stages = |layout: &Layout| -> Vec<(String, String)> {
        fact_bench::protocol::stage_times(layout)
            .unwrap()
            .into_iter()
            .map(|t| {
                assert!(t.seconds > 0.0, "{t:?}");
                (t.stage, t.what)
            })
            .collect()
    };
    let pair = |a: &str, b: &str| (a.to_string(), b.to_string());
    assert_eq!(
        stages(&layout),
        [
            pair("collection", "plug"),
            pair("base", "pi05"),
            pair("post-training", "pi05 plug"),
            pair("rollouts", "pi05 plug"),
            pair("post-training", "fact plug"),
            pair("rollouts", "fact plug"),
        ]
    );
    let table = fact_bench::protocol::breakdown(&layout).unwrap();
    for line in ["collection", "base", "post-training", "rollouts", "total"] {
        assert!(table.contains(line), "{table}");
    }
    assert!(
        table.contains("(2 runs)") && !table.contains("encoder"),
        "{table}"
    );
    // Remove one evaluation's summary and half its rollout log: the rerun trains nothing,
    // finishes the rollouts and writes the same summary.
    let log = evals[1].join("rollouts.jsonl");
    let kept: String = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .take(1)
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&log, kept).unwrap();
    std::fs::remove_file(evals[1].join("summary.json")).unwrap();
    fact_bench::protocol::run(&p, &text, &out, &opt).unwrap();
    // Only the rollouts that ran again added a time.
    assert_eq!(stages(&layout).len(), 7);
    assert_eq!(stages(&layout)[6], pair("rollouts", "fact plug"));
    assert_eq!(modified(&base), base_t, "the base was trained again");
    assert_eq!(modified(&post), post_t, "the post-training ran again");
    for (e, before) in evals.iter().zip(&first) {
        let now = std::fs::read_to_string(e.join("summary.json")).unwrap();
        assert_eq!(&now, before, "{}", e.display());
    }
    // Another experiment in the same folder is refused, naming the folder.
    let other = text.replace("demos = 2", "demos = 3");
    assert_ne!(other, text);
    let e = fact_bench::protocol::run(&Protocol::from_toml(&other).unwrap(), &other, &out, &opt)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&out.display().to_string()) && e.contains("different protocol"),
        "{e}"
    );
}

#[test]
fn a_dagger_round_records_the_policys_rollouts_and_post_trains_on_them_and_the_demonstrations() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let plain = protocol_text();
    let text = plain.replacen("[[method]]", "[dagger]\nepisodes = 2\n\n[[method]]", 1);
    let p = Protocol::from_toml(&text).unwrap();
    assert_eq!(
        p.dagger.as_ref().map(|d| (d.rounds, d.episodes)),
        Some((1, 2))
    );
    let opt = RunOptions {
        only: Vec::new(),
        shard: (0, 1),
        workers: 1,
        device: fact_nn::DeviceKind::Flex,
    };
    fact_bench::protocol::run(&p, &text, &out, &opt).unwrap();
    let layout = Layout(out.clone());
    for m in ["pi05", "fact"] {
        let round = layout.dagger(m, TaskId::Plug, 1);
        // The post-trained policy's own rollouts, at the round's seeds, every frame labelled.
        let data = fact_data::Dataset::open(&round.join("data")).unwrap();
        assert_eq!(data.episodes().len(), 2);
        let seeds: Vec<Option<u64>> = data.episodes().iter().map(|e| e.seed).collect();
        assert_eq!(seeds, [Some(500_000), Some(500_001)]);
        // The round's post-training read the demonstrations and the rollouts, from the base.
        let ck = fact_policy::Checkpoint::read(&round.join("checkpoint.safetensors")).unwrap();
        let cfg: fact_train::TrainConfig = serde_json::from_str(&ck.meta["fact.train"]).unwrap();
        let fact_train::SourceConfig::Lerobot { paths, .. } = cfg.source else {
            panic!("{:?}", cfg.source)
        };
        assert_eq!(
            paths,
            [
                layout.data(TaskId::Plug).display().to_string(),
                round.join("data").display().to_string()
            ]
        );
        assert!(
            cfg.init
                .unwrap()
                .ends_with("base/pi05/checkpoint.safetensors")
        );
        // What was evaluated is the round's policy (the spec beside the log names it).
        let spec: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(fact_eval::rollout::spec_path(
                &layout.eval(m, TaskId::Plug).join("rollouts.jsonl"),
            ))
            .unwrap(),
        )
        .unwrap();
        assert_eq!(
            spec["evaluated"].as_str().unwrap(),
            fact_bench::eval::checkpoint_identity(&round.join("checkpoint.safetensors")).unwrap()
        );
    }
    let stages: Vec<String> = fact_bench::protocol::stage_times(&layout)
        .unwrap()
        .into_iter()
        .map(|t| format!("{}: {}", t.stage, t.what))
        .collect();
    assert!(
        stages.contains(&"dagger rollouts: fact plug round 1".to_string())
            && stages.contains(&"dagger post-training: pi05 plug round 1".to_string()),
        "{stages:?}"
    );
    // The rounds are part of the experiment: the plain protocol's bench is another one.
    let e = fact_bench::protocol::run(&Protocol::from_toml(&plain).unwrap(), &plain, &out, &opt)
        .unwrap_err()
        .to_string();
    assert!(e.contains("different protocol"), "{e}");
}
