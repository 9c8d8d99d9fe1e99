//! The `fact` binary as a user runs it.

mod common;
use common::{fact, is_png};

use std::path::Path;
use std::process::Command;

#[test]
fn schedule_prints_the_papers_figures_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("densities.png");
    let (ok, out, err) = fact(&[
        "schedule",
        "--samples",
        "100000",
        "--plot",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("8.9%"), "{out}");
    assert!(out.contains("54.5%"), "{out}");
    assert!(out.contains("6.1x"), "{out}");
    assert!(is_png(&png));
    let (ok, out, _) = fact(&[
        "schedule",
        "-s",
        "ln:-1.5",
        "-s",
        "ln:0.5",
        "--json",
        "--samples",
        "1000",
    ]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let p = v[1]["p_below_exact"].as_f64().unwrap();
    assert!((p - 0.1877).abs() < 1e-4, "{p}");
    let (ok, _, err) = fact(&["schedule", "-s", "gamma"]);
    assert!(!ok && err.contains("gamma"), "{err}");
}

#[test]
fn model_info_counts_pi05_base_without_allocating_it() {
    let (ok, out, err) = fact(&["model", "info", "--preset", "pi05_base", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let total = v["total"].as_u64().unwrap();
    assert!((2_500_000_000..3_500_000_000).contains(&total), "{total}");
    let (ok, out, _) = fact(&["model", "info", "--preset", "small", "--variant", "pi0"]);
    assert!(ok && out.contains("expert.layers"), "{out}");
    // What the PyTorch replica (bench/pytorch) builds itself from: the config, with the layer
    // count overridden, and the sampling call's multiply-adds by part.
    let args = ["model", "info", "--force", "fact", "--json"];
    let (ok, out, err) = fact(&args);
    assert!(ok, "{err}");
    let four: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (ok, out, err) = fact(&[&args[..], &["--layers", "2"]].concat());
    assert!(ok, "{err}");
    let two: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(four["config"]["attention"]["layers"], 4);
    assert_eq!(two["config"]["attention"]["layers"], 2);
    assert!(
        four["config"]["force"]["method"]["fact"].is_object(),
        "{four}"
    );
    let layers = |v: &serde_json::Value| v["modules"]["backbone.layers"].as_u64().unwrap();
    assert_eq!(layers(&four), 2 * layers(&two));
    for part in ["prefix", "context", "steps", "encoder"] {
        let macs = |v: &serde_json::Value| v["sampling_macs"][part].as_u64().unwrap();
        assert!(macs(&two) > 0, "{part}: {two}");
        // The encoder runs once per call whatever the depth; every other part grows with it.
        if part == "encoder" {
            assert_eq!(macs(&four), macs(&two));
        } else {
            assert!(macs(&four) > macs(&two), "{part}");
        }
    }
    let (ok, _, err) = fact(&["model", "info", "--layers", "0"]);
    assert!(!ok && err.contains("--layers"), "{err}");
}

#[test]
fn model_info_reads_a_lerobot_checkpoint_folder() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fact-policy/tests/fixtures");
    let pi05 = fixtures.join("lerobot_pi05_tiny");
    let (ok, out, err) = fact(&["model", "info", "--checkpoint", pi05.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains("pi05 (lerobot names, F32), 506,064 parameters"),
        "{out}"
    );
    assert!(
        out.contains("8 query heads and 1 key/value head of 16"),
        "{out}"
    );
    assert!(
        out.contains(
            "processor: prompts of 48 positions, states of 8 (Quantiles) and actions of 7 (Quantiles)"
        ),
        "{out}"
    );
    let pi0 = fixtures.join("lerobot_pi0_tiny");
    let (ok, out, err) = fact(&[
        "model",
        "info",
        "--checkpoint",
        pi0.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["variant"], "pi0");
    assert_eq!(v["state_dim"], 32);
    assert_eq!(v["processor"]["state_norm"], "MeanStd");
    // LeRobot's own count less the unused language-model heads and PaliGemma's final norm.
    assert_eq!(v["params"], 474_912);
    let parts: u64 = v["modules"]
        .as_object()
        .unwrap()
        .values()
        .map(|n| n.as_u64().unwrap())
        .sum();
    assert_eq!(parts, 474_912);
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) = fact(&[
        "model",
        "info",
        "--checkpoint",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("config.json"), "{err}");
}

#[test]
fn bench_pi_samples_the_real_architecture_at_reduced_depth() {
    // Real widths (SigLIP So400m, Gemma 2B, the 300M expert), one layer each, a small
    // vocabulary: what `fact bench pi` times at 18 layers, here in about a second.
    let args = [
        "bench",
        "pi",
        "--layers",
        "1",
        "--vision-layers",
        "1",
        "--vocab",
        "64",
        "--cameras",
        "1",
        "--prompt",
        "8",
        "--prompt-real",
        "5",
        "--chunks",
        "1",
        "--json",
    ];
    let (ok, out, err) = fact(&args);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["prefix_tokens"], 256 + 8);
    assert!(v["chunk_s_p50"].as_f64().unwrap() > 0.0, "{v}");
    // One layer each: SigLIP (4.8 GMAC for its 256 tokens, patches and projector), the last,
    // keys-and-values-only, prefix layer over 264 tokens (1.7), ten steps of the expert's 50
    // action tokens (9.4).
    let gmac = v["sampling_gmac"].as_f64().unwrap();
    assert!((14.0..18.0).contains(&gmac), "{gmac}");
    assert!(v["matmul_peak_gflops"].as_f64().unwrap() > 0.0, "{v}");
    // One SigLIP layer (15 M), one Gemma 2B layer (110 M) and one expert layer (24 M).
    let params = v["params"].as_u64().unwrap();
    assert!((150_000_000..165_000_000).contains(&params), "{params}");
    let (ok, _, err) = fact(&["bench", "pi", "--variant", "pi1"]);
    assert!(!ok && err.contains("pi1"), "{err}");
    // Written as a LeRobot folder and loaded back, the same model samples the same figures.
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("pi05");
    let save = [
        &args[..args.len() - 1],
        &["--save", folder.to_str().unwrap()],
    ]
    .concat();
    let (ok, out, err) = fact(&save);
    assert!(ok && out.contains("model.safetensors"), "{out}{err}");
    let (ok, out, err) = fact(&[
        "bench",
        "pi",
        "--load",
        folder.to_str().unwrap(),
        "--cameras",
        "1",
        "--prompt",
        "8",
        "--prompt-real",
        "5",
        "--chunks",
        "1",
        "--json",
    ]);
    assert!(ok, "{err}");
    let w: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(w["params"], v["params"]);
    assert_eq!(w["sampling_gmac"], v["sampling_gmac"]);
    assert!(w["loaded"].as_str().is_some(), "{w}");
}

#[test]
fn train_plot_resume_and_sample_from_a_config() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("run.toml");
    std::fs::write(
        &cfg,
        "preset = \"tiny\"\nsteps = 30\nbatch_size = 8\ncheckpoint_every = 10\nlog_every = 5\n\
         diag_every = 10\nstats_samples = 64\n[source]\nkind = \"synthetic\"\nsamples = 64\nseed = 1\n",
    )
    .unwrap();
    let run = dir.path().join("run");
    let (c, r) = (cfg.to_str().unwrap(), run.to_str().unwrap());
    let (ok, out, err) = fact(&["train", "--config", c, "--out", r, "--plot"]);
    assert!(ok, "{err}");
    assert!(out.contains("checkpoint.safetensors"), "{out}");
    assert!(is_png(&run.join("metrics.png")));
    // Resume with more steps.
    let (ok, _, err) = fact(&[
        "train", "--config", c, "--out", r, "--resume", "--steps", "40",
    ]);
    assert!(ok, "{err}");
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    assert_eq!(last["step"], 40);
    // A new run into the finished one's folder is refused, and nothing is touched; only
    // --overwrite replaces it.
    let before = std::fs::read(run.join("checkpoint.safetensors")).unwrap();
    let (ok, _, err) = fact(&["train", "--config", c, "--out", r, "--steps", "10"]);
    assert!(
        !ok && err.contains("--resume") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(run.join("checkpoint.safetensors")).unwrap(),
        before
    );
    assert_eq!(
        std::fs::read_to_string(run.join("metrics.jsonl")).unwrap(),
        lines
    );
    let (ok, _, err) = fact(&[
        "train",
        "--config",
        c,
        "--out",
        r,
        "--overwrite",
        "--steps",
        "40",
    ]);
    assert!(ok, "{err}");
    let fresh = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let steps = |text: &str| -> Vec<u64> {
        text.lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                    .as_u64()
                    .unwrap()
            })
            .collect()
    };
    // A new run's metrics from step 1 to 40, not the old ones continued.
    assert_eq!(steps(&fresh), steps(&lines));
    assert_eq!(steps(&fresh).first(), Some(&1));

    let ck = run.join("checkpoint.safetensors");
    let obs = dir.path().join("obs.json");
    let (k, o) = (ck.to_str().unwrap(), obs.to_str().unwrap());
    let (ok, out, err) = fact(&[
        "sample",
        "--checkpoint",
        k,
        "--synthetic",
        "3",
        "--save-observation",
        o,
        "--json",
    ]);
    assert!(ok, "{err}");
    let chunk: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(chunk["horizon"], 4);
    assert_eq!(chunk["data"].as_array().unwrap().len(), 4 * 7);
    // The saved observation gives the same chunk for the same seed.
    let (ok, out2, err) = fact(&["sample", "--checkpoint", k, "--observation", o, "--json"]);
    assert!(ok, "{err}");
    assert_eq!(out, out2);
}

#[test]
fn report_power_gives_the_exact_power_and_the_rollouts_needed() {
    // The fall probe's pooled rates (31 % against 17 %): a third of 40-rollout comparisons
    // reach p < .05.
    let (ok, out, err) = fact(&[
        "report",
        "power",
        "--rates",
        "0.309,0.172",
        "--rollouts",
        "40",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("40 rollouts each: p < 0.05 with probability 0.331"),
        "{out}"
    );
    assert!(out.contains("power 0.8 needs about"), "{out}");
    let (ok, out, _) = fact(&["report", "power", "--rates", "0.2,0.3"]);
    assert!(ok && out.contains("never reached"), "{out}");
    for (args, named) in [
        (&["--rates", "1.2,0.3"][..], "1.2"),
        (&["--rates", "0.5"][..], "two rates"),
        (&["--rates", "0.5,0.3", "--rollouts", "0"][..], "--rollouts"),
        (&["--rates", "0.5,0.3", "--alpha", "0"][..], "--alpha"),
    ] {
        let mut a = vec!["report", "power"];
        a.extend_from_slice(args);
        let (ok, _, err) = fact(&a);
        assert!(!ok && err.contains(named), "{args:?}: {err}");
    }
}

#[test]
fn bad_input_fails_cleanly_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "preset = \"tiny\"\nstepz = 3\n").unwrap();
    let out_dir = dir.path().join("r");
    let (ok, _, err) = fact(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("bad.toml") && err.contains("stepz"), "{err}");
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    let (ok, _, err) = fact(&[
        "sample",
        "--checkpoint",
        junk.to_str().unwrap(),
        "--synthetic",
        "0",
    ]);
    assert!(!ok && err.contains("junk.safetensors"), "{err}");
    let (ok, _, err) = fact(&["train", "--config", "/nonexistent/x.toml"]);
    assert!(!ok && err.contains("/nonexistent/x.toml"), "{err}");
    let data = dir.path().join("d");
    let (ok, _, err) = fact(&[
        "collect",
        "--task",
        "button",
        "--episodes",
        "1",
        "--far-aim",
        "80",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("--far-aim") && err.contains("80"),
        "{err}"
    );
    assert!(
        !data.exists(),
        "nothing is written for a refused collection"
    );
}

#[test]
fn quickstart_refuses_a_folder_of_another_protocol() {
    // The quickstart itself takes about 35 minutes (not a test); its protocol is checked by
    // the unit tests of `protocol.rs`. A folder holding another bench is refused by name.
    let dir = tempfile::tempdir().unwrap();
    let smoke = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/smoke.toml");
    std::fs::write(
        dir.path().join("protocol.toml"),
        std::fs::read(smoke).unwrap(),
    )
    .unwrap();
    let (ok, _, err) = fact(&["quickstart", "--out", dir.path().to_str().unwrap()]);
    assert!(!ok && err.contains("different protocol"), "{err}");
}

#[test]
fn pretrain_then_post_train_with_init_and_lora() {
    let dir = tempfile::tempdir().unwrap();
    let base_cfg = dir.path().join("base.toml");
    std::fs::write(
        &base_cfg,
        "preset = \"tiny\"\nsteps = 6\nbatch_size = 8\nstats_samples = 64\n[source]\nkind = \"synthetic\"\nsamples = 64\n",
    )
    .unwrap();
    let base = dir.path().join("base");
    let (ok, _, err) = fact(&[
        "pretrain",
        "--config",
        base_cfg.to_str().unwrap(),
        "--out",
        base.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let fact_cfg = dir.path().join("fact.toml");
    std::fs::write(
        &fact_cfg,
        "steps = 4\nbatch_size = 8\nstats_samples = 64\n[policy]\nhorizon = 4\nstate_dim = 8\nimage_size = 16\n\
         cnn_channels = [4, 8]\nimage_grid = 2\nvocab_size = 64\nmax_text_tokens = 6\nd_backbone = 16\n\
         d_expert = 16\nlayers = 2\nheads = 2\nkv_heads = 2\nhead_dim = 8\nmlp_backbone = 32\nmlp_expert = 32\n\
         [policy.force.method.fact]\n[source]\nkind = \"synthetic\"\nsamples = 64\n",
    )
    .unwrap();
    // pretrain refuses a force policy.
    let (ok, _, err) = fact(&[
        "pretrain",
        "--config",
        fact_cfg.to_str().unwrap(),
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("pretrain"), "{err}");
    let post = dir.path().join("post");
    let ck = base.join("checkpoint.safetensors");
    let (ok, _, err) = fact(&[
        "train",
        "--config",
        fact_cfg.to_str().unwrap(),
        "--out",
        post.to_str().unwrap(),
        "--init",
        ck.to_str().unwrap(),
        "--lora",
        "2",
    ]);
    assert!(ok, "{err}");
    let (ok, out, err) = fact(&[
        "sample",
        "--checkpoint",
        post.join("checkpoint.safetensors").to_str().unwrap(),
        "--synthetic",
        "1",
        "--json",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("horizon"));
}

#[test]
fn collect_inspect_plot_and_train_on_a_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("button");
    let d = ds.to_str().unwrap();
    let (ok, out, err) = fact(&[
        "collect",
        "--task",
        "button",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--out",
        d,
        "--image-size",
        "32",
        "--workspace",
        "0.04,0.0",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("succeeded in 2/2"), "{out}");
    // The simulator settings are recorded beside the data, for evaluation to match.
    let sim: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(d).join("meta/simulator.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        sim["env"]["workspace"]["size"],
        serde_json::json!([0.04, 0.0])
    );
    assert_eq!(sim["env"]["image_size"], 32);
    let (ok, _, err) = fact(&[
        "collect",
        "--task",
        "button",
        "--out",
        d,
        "--workspace",
        "0.5,0.5",
    ]);
    assert!(
        !ok && err.contains("--workspace") && err.contains("0.5,0.5"),
        "{err}"
    );
    let (ok, out, err) = fact(&["dataset", "inspect", d]);
    assert!(ok, "{err}");
    assert!(
        out.contains("2 episodes") && out.contains("success 2"),
        "{out}"
    );
    let png = dir.path().join("ep.png");
    let (ok, _, err) = fact(&[
        "dataset",
        "plot",
        d,
        "--episode",
        "1",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(is_png(&png));
    let (ok, _, err) = fact(&["dataset", "plot", d, "--episode", "7"]);
    assert!(!ok && err.contains("no episode 7"), "{err}");
    // A finished dataset is not overwritten.
    let (ok, _, err) = fact(&["collect", "--task", "button", "--episodes", "2", "--out", d]);
    assert!(!ok && err.contains("finished dataset"), "{err}");
    // Training reads it: its 32 x 32 images are resized to the policy's 64 x 64, which
    // `fact dataset inspect --config` says before anything trains.
    let cfg = dir.path().join("train.toml");
    std::fs::write(&cfg, format!("preset = \"small\"\nsteps = 2\nbatch_size = 4\n[source]\nkind = \"lerobot\"\npaths = [{d:?}]\n")).unwrap();
    let (ok, out, err) = fact(&["dataset", "inspect", d, "--config", cfg.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains("observation.images.wrist (32 x 32), resized to 64 x 64")
            && out.contains("observation.wrench as (27, 6) windows"),
        "{out}"
    );
    let (ok, _, err) = fact(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("run").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    // `fact probe force`: a plain policy's actions do not move when another episode's F/T is
    // put in; FACT's do (after a few steps its zero-initialised force paths are live).
    let moved = |force: &str| -> f64 {
        let cfg = dir.path().join(format!("probe-{force}.toml"));
        std::fs::write(&cfg, format!(
            "steps = 3\nbatch_size = 4\nstats_samples = 32\n[policy]\nhorizon = 4\nstate_dim = 14\nimage_size = 32\n\
             cnn_channels = [4, 8]\nimage_grid = 2\nvocab_size = 64\nmax_text_tokens = 6\nd_backbone = 16\n\
             d_expert = 16\nlayers = 2\nheads = 2\nkv_heads = 2\nhead_dim = 8\nmlp_backbone = 32\nmlp_expert = 32\n\
             {force}[source]\nkind = \"lerobot\"\npaths = [{d:?}]\n"
        )).unwrap();
        let run = dir.path().join(format!("probe-run-{}", force.len()));
        let (ok, _, err) = fact(&[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        let ck = run.join("checkpoint.safetensors");
        let probe = |extra: &[&str]| -> serde_json::Value {
            let mut args = vec![
                "probe",
                "force",
                "--checkpoint",
                ck.to_str().unwrap(),
                "--dataset",
                d,
                "--json",
            ];
            args.extend_from_slice(extra);
            let (ok, out, err) = fact(&args);
            assert!(ok, "{err}");
            serde_json::from_str(&out).unwrap()
        };
        let p = probe(&["--frames", "6"]);
        assert_eq!(p["variants"][0]["input"], "own F/T");
        assert_eq!(p["variants"][0]["moved_mm"], 0.0);
        assert!(p["spread_mm"].as_f64().unwrap() > 0.0, "{p}");
        // `--fall`: frames with a fall of the push force in the history, in the current window
        // and nowhere; a plain policy does the same with the fall and without it.
        let f = probe(&[
            "--frames",
            "4",
            "--contact",
            "0.2",
            "--fall",
            "0.1",
            "--execute",
            "4",
        ]);
        let out = f.to_string();
        let rows = f["rows"].as_array().unwrap();
        let places: Vec<&str> = rows
            .iter()
            .map(|r| r["fall_in"].as_str().unwrap())
            .collect();
        assert_eq!(places, ["history", "current window", "nowhere"], "{out}");
        assert!(rows[1]["frames"].as_u64().unwrap() > 0, "{out}");
        if force.is_empty() {
            for r in rows {
                assert_eq!(
                    r["variants"][0]["push_mm"], r["variants"][1]["push_mm"],
                    "{out}"
                );
            }
        }
        p["variants"][1]["moved_mm"].as_f64().unwrap()
    };
    assert_eq!(moved(""), 0.0);
    assert!(moved("[policy.force.method.fact]\n") > 0.0);
    // The localisation probe trains the image encoder on one episode and measures it on the
    // other, beside a blind guess.
    let probe = |extra: &[&str]| {
        let mut args = vec![
            "probe",
            "localise",
            "--dataset",
            d,
            "--steps",
            "2",
            "--batch-size",
            "2",
            "--every",
            "20",
        ];
        args.extend_from_slice(extra);
        fact(&args)
    };
    for encoder in ["grid", "keypoints"] {
        let (ok, out, err) = probe(&[
            "--encoder",
            encoder,
            "--coords",
            "--held-out",
            "0.5",
            "--json",
        ]);
        assert!(ok, "{err}");
        let p: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(p["episodes"], serde_json::json!([1, 1]), "{out}");
        assert_eq!(p["vision"]["encoder"], encoder);
        assert_eq!(p["rows"].as_array().unwrap().len(), 5, "{out}");
        let start = &p["rows"][1];
        assert_eq!(start["probe"]["frames"], 1, "{out}");
        // At the first frame the tool is centimetres from the object.
        assert!(
            start["blind"]["median_xy_mm"].as_f64().unwrap() > 10.0,
            "{out}"
        );
    }
    // The probe's encoder is where a policy's training can start: a policy with its image
    // encoder takes it, one with another (coordinate channels) is refused naming the file.
    let enc = dir.path().join("encoder.safetensors");
    let (ok, _, err) = probe(&["--save-encoder", enc.to_str().unwrap()]);
    assert!(ok, "{err}");
    for (k, vision) in ["", "[policy.vision]\ncoords = true\n"].iter().enumerate() {
        let cfg = dir.path().join(format!("enc-{k}.toml"));
        std::fs::write(&cfg, format!(
            "steps = 1\nbatch_size = 2\nstats_samples = 32\nlog_every = 1\n[policy]\nimage_size = 32\n{vision}[source]\nkind = \"lerobot\"\npaths = [{d:?}]\n"
        )).unwrap();
        let (ok, _, err) = fact(&[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            dir.path().join(format!("enc-run-{k}")).to_str().unwrap(),
            "--init-vision",
            enc.to_str().unwrap(),
        ]);
        if vision.is_empty() {
            assert!(ok, "{err}");
            // The run records where its encoder came from.
            let ck = dir.path().join("enc-run-0/checkpoint.safetensors");
            let (_, meta) = fact_nn::params::read_safetensors(&ck).unwrap();
            assert!(
                meta["fact.train"].contains("encoder.safetensors"),
                "{meta:?}"
            );
        } else {
            assert!(
                !ok && err.contains("encoder.safetensors") && err.contains("fact.encoder"),
                "{err}"
            );
        }
    }
    // A trained policy's encoder, frozen: only the MLP learns. A policy of another encoder
    // is refused, naming its checkpoint.
    let probe_from = |ck: &Path| probe(&["--from", ck.to_str().unwrap(), "--frozen", "--json"]);
    let (ok, out, err) = probe_from(&dir.path().join("enc-run-0/checkpoint.safetensors"));
    assert!(ok, "{err}");
    let p: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(p["frozen"], true);
    // The MLP alone: its two layers' weights and biases.
    let width = 2 * 16 * 128;
    assert_eq!(p["parameters"], width * 128 + 128 + 128 * 3 + 3, "{out}");
    let other = dir.path().join("probe-run-0/checkpoint.safetensors");
    let (ok, _, err) = probe_from(&other);
    assert!(!ok && err.contains("probe-run-0"), "{err}");
    let (ok, _, err) = fact(&["probe", "localise", "--dataset", d, "--encoder", "pixels"]);
    assert!(
        !ok && err.contains("pixels") && err.contains("grid or keypoints"),
        "{err}"
    );
    // The checkpoint records where its data placed objects: an evaluation places them the
    // same way once the dataset has moved away.
    let ck = dir.path().join("probe-run-0/checkpoint.safetensors");
    std::fs::rename(d, dir.path().join("moved")).unwrap();
    let (ok, _, err) = fact(&[
        "eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--task",
        "button",
        "--rollouts",
        "1",
        "--timeout",
        "0.2",
        "--out",
        dir.path().join("eval").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("objects over 4 x 0 cm"), "{err}");
    // Over an area, the evaluation maps where each object stood.
    assert!(is_png(&dir.path().join("eval/localisation.png")));
}

#[test]
fn a_collection_aiming_from_afar_records_its_aim() {
    let dir = tempfile::tempdir().unwrap();
    for (aim, want) in [("8", Some(0.008)), ("0", None)] {
        let ds = dir.path().join(format!("button-{aim}"));
        let (ok, out, err) = fact(&[
            "collect",
            "--task",
            "button",
            "--episodes",
            "1",
            "--image-size",
            "16",
            "--far-aim",
            aim,
            "--out",
            ds.to_str().unwrap(),
        ]);
        assert!(ok && out.contains("1/1"), "{out}\n{err}");
        let sim: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(ds.join("meta/simulator.json")).unwrap())
                .unwrap();
        assert_eq!(sim["demonstrator"]["far_aim"].as_f64(), want, "{sim}");
    }
}

#[test]
fn a_killed_collection_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("key");
    let d = ds.to_str().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_fact"))
        .args([
            "collect",
            "--task",
            "key",
            "--episodes",
            "6",
            "--out",
            d,
            "--workers",
            "1",
            "--image-size",
            "16",
        ])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let first = ds.join(".staging/episode-000000.parquet");
    let t = std::time::Instant::now();
    while !first.exists() && t.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(first.exists(), "no episode was staged");
    let (ok, _, err) = fact(&["dataset", "inspect", d]);
    assert!(!ok && err.contains("fact collect"), "{err}");
    let (ok, out, err) = fact(&[
        "collect",
        "--task",
        "key",
        "--episodes",
        "6",
        "--out",
        d,
        "--workers",
        "2",
        "--image-size",
        "16",
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("resuming"), "{err}");
    assert!(out.contains("6 episodes"), "{out}");
    let (ok, out, _) = fact(&["dataset", "inspect", d]);
    assert!(ok && out.contains("6 episodes"), "{out}");
}

#[test]
fn every_command_that_runs_a_policy_takes_the_same_device_flag() {
    let commands: [&[&str]; 9] = [
        &["train", "--config", "x.toml"],
        &["sample", "--checkpoint", "x"],
        &["eval", "--checkpoint", "x"],
        &["serve", "--checkpoint", "x"],
        &["run", "--checkpoint", "x"],
        &["bench", "--protocol", "x.toml"],
        &["quickstart"],
        &["probe", "force", "--checkpoint", "x", "--dataset", "d"],
        &["bench", "serve"],
    ];
    for args in commands {
        let mut with: Vec<&str> = args.to_vec();
        with.extend(["--device", "tpu"]);
        let (ok, _, err) = fact(&with);
        assert!(
            !ok && err.contains("--device") && err.contains("tpu"),
            "{args:?}: {err}"
        );
        let (ok, help, _) = fact(&[args.to_vec(), vec!["--help"]].concat());
        assert!(ok && help.contains("--device <DEVICE>"), "{args:?}: {help}");
    }
}

#[test]
fn vision_lora_is_refused_for_facts_own_encoder() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/synthetic-tiny.toml");
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, err) = fact(&[
        "train",
        "--config",
        config.to_str().unwrap(),
        "--lora",
        "4",
        "--lora-vision",
        "--out",
        dir.path().join("run").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("lora.vision"), "{err}");
}
