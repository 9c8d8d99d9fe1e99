//! A small necessity check end to end: calibration, the demonstrator and every agent of the
//! sweep run, and the counts add up.

use fact_core::TaskId;
use fact_eval::necessity::{NecessityConfig, check_task, episode_count};

#[test]
fn a_small_necessity_check_runs_every_agent() {
    let cfg = NecessityConfig {
        episodes: 2,
        calibration: 3,
        seed: 2_000_000,
        workers: 2,
        timeout: 20.0,
    };
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let r = check_task(TaskId::Button, &cfg, &|| {
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(calls.into_inner(), episode_count(TaskId::Button, &cfg));
    assert_eq!(r.demonstrator.trials, 2);
    assert_eq!(r.demonstrator.successes, 2, "the button demonstrator");
    // Every calibration demonstration succeeded and released.
    assert_eq!(r.calibration.forces.len(), 3);
    assert!(
        r.calibration
            .forces
            .iter()
            .all(|&f| (3.0..15.0).contains(&f))
    );
    assert!(r.calibration.times.iter().all(|&t| t > 0.3));
    assert_eq!(r.agents.len(), 44);
    assert!(r.agents.iter().all(|a| a.counts.trials == 2));
}
