use fact_core::TaskId;
use fact_sim::{Env, EnvConfig, demonstrator_for, plain_demonstrator_for};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task: TaskId = args[1].parse().unwrap();
    let n: u64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(3);
    let cameras = args.get(3).map(|s| s == "cam").unwrap_or(false);
    let verbose = std::env::var("V").is_ok();
    let mut env = Env::new(task, {
        let mut c = EnvConfig {
            cameras,
            ..Default::default()
        };
        // ARM_FRICTION=0.1 overrides the residual joint friction (a share of the Panda's).
        if let Ok(v) = std::env::var("ARM_FRICTION") {
            c.arm.friction_residual = v.parse().unwrap();
        }
        c
    })
    .unwrap();
    let mut ok = 0;
    // SEED0=2000000: start at another seed (the necessity bench's episodes start there).
    let seed0: u64 = std::env::var("SEED0")
        .map(|v| v.parse().unwrap())
        .unwrap_or(0);
    for seed in seed0..seed0 + n {
        let t = std::time::Instant::now();
        let mut obs = env.reset(seed).unwrap();
        // PLAIN=1: the demonstrator without slips (what force-free agents are built on).
        let mut ex = if std::env::var("PLAIN").is_ok() {
            plain_demonstrator_for(task, seed)
        } else {
            demonstrator_for(task, seed)
        };
        let mut slipped = false;
        if verbose {
            eprintln!("goal {:?}", env.goal().unwrap());
        }
        let status = loop {
            let goal = env.goal().unwrap().clone();
            let a = ex.act(&obs, &goal);
            slipped |= ex.intended().is_some();
            let (o, st) = env.step(&a).unwrap();
            obs = o;
            if verbose {
                let i = env.info().unwrap();
                let (p, r) = env.tcp_and_reference().unwrap();
                let fzs: Vec<f32> = (0..27).map(|k| obs.wrench.0[k * 6 + 2]).collect();
                let lo = fzs.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = fzs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mean = fzs.iter().sum::<f32>() / fzs.len() as f32;
                eprintln!(
                    "t {:.2} a {:?} p {:.4?} ref {:.4?} win {lo:.2}..{hi:.2} mean {mean:.3} fz {:.2} f {:.2} prog {:.2}",
                    i.time,
                    &a[..3],
                    p,
                    r,
                    fact_sim_fz(&obs),
                    i.contact_force,
                    i.progress
                );
            }
            if st.done() {
                break st;
            }
        };
        let i = env.info().unwrap();
        if status == fact_sim::Status::Success {
            ok += 1;
        }
        println!(
            "seed {seed}: {status:?}{} t {:.2}s steps {} peak {:.1} N onset {:?} wall {:.2}s",
            if slipped { " (slipped)" } else { "" },
            i.time,
            i.steps,
            i.peak_force,
            i.contact_onset.map(|v| (v * 100.0).round() / 100.0),
            t.elapsed().as_secs_f64()
        );
    }
    println!("{ok}/{n}");
}
fn fact_sim_fz(o: &fact_core::Observation) -> f32 {
    o.wrench.0[26 * 6 + 2]
}
