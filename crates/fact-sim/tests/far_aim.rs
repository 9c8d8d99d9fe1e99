//! The demonstrators' aim from afar ([`fact_sim::FarAim`]): they fly towards a place off the
//! object, correct on the way in, and then do what the straight-flying demonstrator does.

use fact_core::TaskId;
use fact_sim::{
    Demonstrator, Env, EnvConfig, FarAim, Status, Workspace, demonstrator_aiming, demonstrator_for,
    far_share,
};

/// The demonstrator's episode on `seed` over the quickstart's area: the horizontal TCP path,
/// the true entry point and the final status.
fn fly(
    task: TaskId,
    seed: u64,
    mut ex: Box<dyn Demonstrator>,
) -> (Vec<[f64; 2]>, [f64; 2], Status) {
    let mut e = Env::new(
        task,
        EnvConfig {
            cameras: false,
            image_size: 16,
            timeout: 30.0,
            workspace: Workspace {
                center: [0.5, 0.0],
                size: [0.15, 0.24],
            },
            ..Default::default()
        },
    )
    .unwrap();
    let mut obs = e.reset(seed).unwrap();
    let entry = e.goal().unwrap().entry;
    let mut path = Vec::new();
    loop {
        let goal = e.goal().unwrap().clone();
        let mut a = ex.act(&obs, &goal);
        e.from_measured(&mut a).unwrap();
        let (o, st) = e.step(&a).unwrap();
        path.push([o.state[0] as f64, o.state[1] as f64]);
        obs = o;
        if st.done() {
            return (path, [entry[0], entry[1]], st);
        }
    }
}

/// The largest horizontal distance of `path` from the straight line between its first point
/// and `to` (m).
fn bend(path: &[[f64; 2]], to: [f64; 2]) -> f64 {
    let from = path[0];
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let len = dx.hypot(dy).max(1e-9);
    path.iter()
        .map(|p| ((p[0] - from[0]) * dy - (p[1] - from[1]) * dx).abs() / len)
        .fold(0.0, f64::max)
}

#[test]
fn far_share_is_all_far_away_and_none_near() {
    assert_eq!(far_share(0.2), 1.0);
    assert_eq!(far_share(0.031), 1.0);
    assert_eq!(far_share(0.005), 0.0);
    assert_eq!(far_share(0.0), 0.0);
    assert!((far_share(0.0175) - 0.5).abs() < 1e-12);
}

#[test]
fn an_aim_from_afar_bends_the_flight_and_still_succeeds() {
    for task in [TaskId::Button, TaskId::Key] {
        // Every draw lies within 3 sigma; take the first seed whose error is over 10 mm, so
        // that the detour it makes stands out of the straight flight's.
        let far = |seed| FarAim::new(demonstrator_for(task, seed), seed, 0.008).far();
        let radius = |seed| far(seed)[0].hypot(far(seed)[1]);
        assert!((0..50).all(|s| radius(s) > 0.0 && radius(s) <= 0.024 + 1e-12));
        let seed = (0..50).find(|&s| radius(s) > 0.010).expect("a large draw");
        let (straight, entry, st) = fly(task, seed, demonstrator_for(task, seed));
        assert_eq!(st, Status::Success, "{task} straight");
        let (aimed, entry2, st) = fly(task, seed, demonstrator_aiming(task, seed, 0.008));
        assert_eq!(entry, entry2);
        assert_eq!(st, Status::Success, "{task} aiming from afar");
        // The straight flight heads for the entry point; the aimed one first for a place
        // off it (beside the line or short of the entry: step for step centimetres from the
        // straight one), and comes back.
        let b0 = bend(&straight, entry);
        assert!(b0 < 0.003, "{task}: straight flight bends by {b0}");
        let apart = straight
            .iter()
            .zip(&aimed)
            .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]))
            .fold(0.0, f64::max);
        assert!(
            apart > 0.005,
            "{task}: the flights are at most {apart} apart"
        );
        // By the end both work the object at the same place within the near error.
        let (e0, e1) = (straight.last().unwrap(), aimed.last().unwrap());
        assert!(
            (e0[0] - e1[0]).hypot(e0[1] - e1[1]) < 0.002,
            "{e0:?} {e1:?}"
        );
    }
}

#[test]
fn no_aim_error_is_the_recording_demonstrator() {
    let (a, _, sa) = fly(TaskId::Button, 7, demonstrator_for(TaskId::Button, 7));
    let (b, _, sb) = fly(
        TaskId::Button,
        7,
        demonstrator_aiming(TaskId::Button, 7, 0.0),
    );
    assert_eq!((&a, sa), (&b, sb));
    // Nor does an aim that is not a finite positive length.
    for bad in [f64::NAN, f64::INFINITY, -0.01] {
        let far = FarAim::new(demonstrator_for(TaskId::Button, 7), 7, bad).far();
        assert_eq!(far, [0.0; 3], "{bad}");
        let (c, _, sc) = fly(
            TaskId::Button,
            7,
            demonstrator_aiming(TaskId::Button, 7, bad),
        );
        assert_eq!((&a, sa), (&c, sc), "{bad}");
    }
}
