//! Rollout-style sampling calls of the small policy, for instruction counts: wall-clock
//! timings on a shared 2-core VM wander by tens of percent, instruction counts do not.
//!
//! ```sh
//! cargo build --release -p fact-policy --example latency_probe
//! for m in none fact; do for k in 5 25; do
//!   RAYON_NUM_THREADS=1 valgrind --tool=callgrind --callgrind-out-file=/dev/null \
//!     target/release/examples/latency_probe $m $k 2>&1 | grep Collected
//! done; done
//! ```
//!
//! (count at 25 calls - count at 5) / 20 is one call's instructions; each call pushes one new
//! F/T window, as in a rollout, so FACT's window cache encodes one window per call.

use fact_core::{ForceWindow, Observation};
use fact_policy::force::FactConfig;
use fact_policy::{ForceMethod, NormStats, Policy, PolicyConfig, PolicyModel};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (Some(method), Some(calls)) = (args.get(1), args.get(2).and_then(|k| k.parse().ok()))
    else {
        eprintln!(
            "usage: latency_probe none|fact|fact-no-history|fact-no-current CALLS [small|pi05_base] [LAYERS]"
        );
        std::process::exit(2);
    };
    let device = burn::tensor::Device::flex();
    let mut c = match args.get(3).map(String::as_str) {
        None | Some("small") => PolicyConfig::small(),
        Some("pi05_base") => {
            // The prompt's token ids only index the embedding: a small vocabulary times the
            // same sampling and spares the 2 GB table.
            let mut c = PolicyConfig::pi05_base();
            c.language.vocab_size = 1024;
            c
        }
        Some(p) => {
            eprintln!("preset {p}: expected small or pi05_base");
            std::process::exit(2);
        }
    };
    if let Some(l) = args.get(4).and_then(|l| l.parse().ok()) {
        c.attention.layers = l;
    }
    match method.as_str() {
        "none" => {}
        "fact" => c = c.with_force(ForceMethod::Fact(FactConfig::default()), false),
        "fact-no-history" | "fact-no-current" => {
            let f = FactConfig {
                history: method == "fact-no-current",
                current: method == "fact-no-history",
                ..FactConfig::default()
            };
            c = c.with_force(ForceMethod::Fact(f), false);
        }
        _ => {
            eprintln!("methods: none, fact, fact-no-history, fact-no-current");
            std::process::exit(2);
        }
    }
    let p = Policy::new(
        PolicyModel::new(&c, 0, &device),
        NormStats::identity(c.state_dim, c.action_dim),
        device,
    );
    let mut o = Observation::blank(
        c.vision.cameras,
        c.vision.image_size,
        c.state_dim,
        "push the button",
    );
    for i in 0..calls {
        o.push_window(ForceWindow(vec![-0.1 * i as f32; ForceWindow::LEN]));
        std::hint::black_box(p.predict(&o, i as u64).expect("a blank observation fits"));
    }
}
