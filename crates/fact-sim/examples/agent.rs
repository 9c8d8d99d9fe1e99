//! Runs one force-free agent (`fact_sim::agents`) on seeded episodes and prints each outcome:
//! `cargo run --release -p fact-sim --example agent -- button stall 0.0037 3 20` (task, family,
//! offset in m, the family's parameter, episodes); `V=1` prints every step.
use fact_core::TaskId;
use fact_sim::agents::{AgentSpec, Family, ForceFree};
use fact_sim::{Env, EnvConfig, Status};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task: TaskId = args[1].parse().expect("task");
    let family = match args[2].as_str() {
        "stall" => Family::Stall,
        "depth" => Family::Depth,
        "time" => Family::Time,
        "periodic" => Family::Periodic,
        "probe" => Family::Probe,
        _ => Family::Reconstruct,
    };
    let offset: f64 = args[3].parse().expect("offset");
    let param: f64 = args[4].parse().expect("param");
    let n: u64 = args.get(5).map_or(10, |s| s.parse().expect("episodes"));
    let verbose = std::env::var("V").is_ok();
    let spec = AgentSpec {
        family,
        offset,
        param,
    };
    let mut env = Env::new(
        task,
        EnvConfig {
            cameras: false,
            timeout: 60.0,
            ..Default::default()
        },
    )
    .expect("env");
    let mut ok = 0;
    for seed in 2_000_000..2_000_000 + n {
        let mut obs = env.reset(seed).expect("reset");
        let mut agent = ForceFree::new(task, spec, seed, 1500.0);
        let st = loop {
            let goal = env.goal().expect("goal").clone();
            let a = agent.act(&obs, &goal);
            let (o, st) = env.step(&a).expect("step");
            if verbose {
                let i = env.info().expect("info");
                eprintln!(
                    "t {:.2} a {:.5} z {:.5} f {:.2} sustained-peak {:.2} prog {:.2}",
                    i.time, a[2], o.state[2], i.contact_force, i.peak_force, i.progress
                );
            }
            obs = o;
            if st.done() {
                break st;
            }
        };
        if st == Status::Success {
            ok += 1;
        }
        println!(
            "seed {seed}: {st:?} peak {:.1} N",
            env.info().expect("info").peak_force
        );
    }
    println!("{ok}/{n}");
}
