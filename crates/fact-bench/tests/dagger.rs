//! DAgger's data step: a policy's rollout recorded with the demonstrator's actions. The frames
//! are the policy's own (its observations, its outcome), each labelled with what the
//! demonstrator says for exactly that observation; a policy that pushes on past the key's seat
//! is told to let go at once.

use std::sync::{Arc, Mutex};

use fact_bench::dagger::relabelled_episode;
use fact_core::{ActionChunk, ActorError, Observation, TaskId};
use fact_eval::Actor;
use fact_sim::{Demonstrator, Env, EnvConfig, Goal, plain_demonstrator_for};

/// The key's demonstrator, except that it never lets go: once it would release, it repeats its
/// last push. What it executed is kept in `taken`.
struct PushesOn {
    demonstrator: Box<dyn Demonstrator>,
    goal: Goal,
    last_push: [f32; 7],
    taken: Arc<Mutex<Vec<[f32; 7]>>>,
    /// The step on which its demonstrator would have let go (a person's reaction time after
    /// the click).
    would_release: Arc<Mutex<Option<usize>>>,
}

impl Actor for PushesOn {
    fn reset(&mut self) -> Result<(), ActorError> {
        Ok(())
    }

    fn act(&mut self, obs: &Observation, _seed: u64) -> Result<ActionChunk, ActorError> {
        let mut a = self.demonstrator.act(obs, &self.goal);
        if self.demonstrator.released() {
            let step = self.taken.lock().unwrap().len();
            self.would_release.lock().unwrap().get_or_insert(step);
            a = self.last_push;
        } else if self.demonstrator.pushing() {
            self.last_push = a;
        }
        self.taken.lock().unwrap().push(a);
        Ok(ActionChunk::new(1, 7, a.to_vec()).expect("shape"))
    }
}

#[test]
fn a_rollout_is_recorded_with_the_demonstrators_actions_and_an_overpush_is_told_to_let_go() {
    let cfg = EnvConfig {
        cameras: false,
        timeout: 30.0,
        ..Default::default()
    };
    let mut env = Env::new(TaskId::Key, cfg).unwrap();
    let seed = 3;
    env.reset(seed).unwrap();
    let goal = env.goal().unwrap().clone();
    let goal_entry = goal.entry;
    let taken = Arc::new(Mutex::new(Vec::new()));
    let would_release = Arc::new(Mutex::new(None));
    let mut actor = PushesOn {
        demonstrator: plain_demonstrator_for(TaskId::Key, seed),
        goal,
        last_push: [0.0; 7],
        taken: taken.clone(),
        would_release: would_release.clone(),
    };
    let ep = relabelled_episode(&mut env, &mut actor, TaskId::Key, seed, 1).unwrap();
    let taken = taken.lock().unwrap().clone();

    // One frame per executed step, and the outcome is the actor's: pushing on breaks the lock.
    assert_eq!(ep.frames.len(), taken.len());
    assert!(!ep.success, "{:?}", ep.failure);
    assert_eq!(ep.seed, seed);
    let labels: Vec<[f32; 3]> = ep
        .frames
        .iter()
        .map(|f| [f.action[0], f.action[1], f.action[2]])
        .collect();

    // Until the hover point the labeller steps towards the true one (it has no perception
    // error), from the frame's own pose: the step's length depends on the distance, so a label
    // taken from another frame's pose would be off.
    let above = [goal_entry[0], goal_entry[1], goal_entry[2] + 0.03];
    let mut approach = 0;
    for (i, (f, l)) in ep.frames.iter().zip(&labels).enumerate() {
        let p = [f.state[0] as f64, f.state[1] as f64, f.state[2] as f64];
        if p[2] < above[2] + 0.002 {
            break;
        }
        let d = [above[0] - p[0], above[1] - p[1], above[2] - p[2]];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let step = (0.12f64.min(3.0 * dist) / 15.0).max(0.0006).min(dist);
        for k in 0..3 {
            let want = d[k] * step / dist;
            assert!(
                (l[k] as f64 - want).abs() < 2e-6,
                "frame {i} axis {k}: {} vs {want}",
                l[k]
            );
        }
        approach += 1;
    }
    assert!(approach > 10, "{approach} approach frames");
    let first_push = taken
        .iter()
        .position(|a| a[2] < -0.0009 && a[0] == 0.0 && a[1] == 0.0)
        .expect("the actor pushes");

    // Once the key is seated the labeller lets go at once, while the actor pushes on: labels of
    // no push (0) or a lift (+), never a push, on the frames where the actor pushed down.
    let overpushed: Vec<usize> = (0..taken.len())
        .filter(|&i| taken[i][2] < 0.0 && labels[i][2] >= 0.0 && i > first_push)
        .collect();
    assert!(
        overpushed.len() >= 3,
        "labels after the push began: {:?}",
        &labels[first_push..]
    );
    // It lets go when the simulator says the key is seated, before the recording
    // demonstrator, which feels the click and reacts a person's time later (1 to 8 steps).
    let from = overpushed[0];
    let would = would_release
        .lock()
        .unwrap()
        .expect("the demonstrator felt the seat");
    assert!(from < would, "labeller {from}, demonstrator {would}");
    // From then on no label pushes again: the demonstrator does not push after it has felt
    // the seat.
    assert!(
        labels[from..].iter().all(|l| l[2] >= 0.0),
        "{:?}",
        &labels[from..]
    );
}
