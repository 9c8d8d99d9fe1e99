//! Scripted demonstrators in place of the paper's haptic teleoperation. They know the target
//! pose (privileged) with a realistic perception error (about 1 to 2 mm), move at human-like
//! speeds that shrink near the target (the paper's delta collapse at contact), and use the F/T
//! window for their contact strategies: search on rim contact, push until the seating signature,
//! stop at the hard stop, probe until the latch, regulate force while erasing.

mod button;
mod erase;
mod insert;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use fact_core::{Observation, TaskId, WINDOW_LEN, WRENCH_DIM};

use crate::math::{V3, norm, scale, sub};
use crate::tasks::Goal;

/// Policy period (s).
pub(crate) const DT: f64 = 1.0 / 15.0;

/// A demonstrator: one action `[dx, dy, dz, dax, day, daz, gripper]` per 15 Hz step.
pub trait Expert: Send {
    /// The next action for an observation, given the privileged goal.
    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7];
    /// Whether the demonstrator has reached its contact phase (pushing a part, pressing the
    /// button, wiping): what came before is approach, descent and search.
    fn pushing(&self) -> bool;
    /// Whether the demonstrator has felt the task done and let go (it only releases and holds
    /// from now on).
    fn released(&self) -> bool;
}

/// The demonstrator of a task, its perception error drawn from `seed`.
pub fn expert_for(task: TaskId, seed: u64) -> Box<dyn Expert> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6578_7065_7274);
    let err = perception_error(&mut rng);
    let reaction = Reaction::new(rng.random_range(REACTION_STEPS.0..=REACTION_STEPS.1));
    match task {
        TaskId::Plug | TaskId::Usb => Box::new(insert::InsertExpert::new(
            err,
            insert::Style::FrictionFit,
            reaction,
        )),
        TaskId::Key => Box::new(insert::InsertExpert::new(
            err,
            insert::Style::ClickSeat,
            reaction,
        )),
        TaskId::Button => Box::new(button::ButtonExpert::new(err, reaction)),
        TaskId::Erase => Box::new(erase::EraseExpert::new(err)),
    }
}

/// A person's reaction time to a felt event, in 15 Hz steps after the step whose F/T window
/// shows it, uniform per episode: 1 to 3 steps (67-200 ms, 67-267 ms after the event itself,
/// which may fall anywhere in its window), the range of simple reaction times to touch and of
/// haptic teleoperation. The demonstrators keep doing what they did until then. Without it,
/// every demonstration released on the very step its window showed the seat, so a learned
/// policy never saw an event in its F/T history while it was still pushing: the states a
/// policy that replans every few steps meets right after the event were in no demonstration.
pub(crate) const REACTION_STEPS: (u32, u32) = (1, 3);

/// The delayed response to an event: [`Reaction::due`] turns true `delay` steps after the
/// first step that felt it, and stays true.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Reaction {
    delay: u32,
    left: Option<u32>,
}

impl Reaction {
    /// Respond `delay` steps after the event is felt (0: at once).
    pub(crate) fn new(delay: u32) -> Self {
        Self { delay, left: None }
    }

    /// Feed this step's detection; whether the response is due now. An event felt once
    /// counts: a person who felt the click does not need to feel it again.
    pub(crate) fn due(&mut self, felt: bool) -> bool {
        if self.left.is_none() && felt {
            self.left = Some(self.delay);
        }
        match self.left {
            Some(0) => true,
            Some(n) => {
                self.left = Some(n - 1);
                false
            }
            None => false,
        }
    }
}

/// Perception error of the target position: 1.2 mm per horizontal axis, 0.3 mm vertical,
/// clipped at 2.5 mm.
fn perception_error(rng: &mut ChaCha8Rng) -> V3 {
    let h = Normal::new(0.0, 0.0012).expect("valid");
    let v = Normal::new(0.0, 0.0003).expect("valid");
    let e = [h.sample(rng), h.sample(rng), v.sample(rng)];
    let n = norm([e[0], e[1], 0.0]);
    if n > 0.0025 {
        [e[0] * 0.0025 / n, e[1] * 0.0025 / n, e[2]]
    } else {
        e
    }
}

/// The tool centre point from the observation's state (m).
pub(crate) fn tcp(obs: &Observation) -> V3 {
    [
        obs.state[0] as f64,
        obs.state[1] as f64,
        obs.state[2] as f64,
    ]
}

/// The push force along the tool axis: mean `fz` over the last `n` samples of the window (N).
pub fn push_force(obs: &Observation, n: usize) -> f64 {
    let w = &obs.wrench.0;
    let n = n.clamp(1, WINDOW_LEN);
    (WINDOW_LEN - n..WINDOW_LEN)
        .map(|i| w[i * WRENCH_DIM + 2] as f64)
        .sum::<f64>()
        / n as f64
}

/// Whether the current window holds a click: its `fz` spans more than a quarter of the push's
/// `peak` (N) within the window (a steady push spans a few hundredths of that).
pub(crate) fn click(obs: &Observation, peak: f64) -> bool {
    let (lo, hi) = (0..WINDOW_LEN)
        .map(|i| obs.wrench.0[i * WRENCH_DIM + 2] as f64)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    hi - lo > 0.25 * peak
}

/// The largest fall of `fz` within the current window: the highest sample minus the lowest
/// one after it (N). A click shows as a fall; a steady or rising push as none.
pub(crate) fn window_fall(obs: &Observation) -> f64 {
    let mut peak = f64::NEG_INFINITY;
    let mut fall = 0.0f64;
    for i in 0..WINDOW_LEN {
        let v = obs.wrench.0[i * WRENCH_DIM + 2] as f64;
        peak = peak.max(v);
        fall = fall.max(peak - v);
    }
    fall
}

/// A step towards `target` at up to `vmax` (m/s), slowing in proportion to the distance
/// (gain 1/s) so deltas shrink as the target nears, but never below [`MIN_STEP`] (or the whole
/// distance): the arm's joint friction holds a smaller command where it is, so a person
/// teleoperating it moves in deliberate small steps rather than ever smaller ones.
pub(crate) fn toward(from: V3, target: V3, vmax: f64, gain: f64) -> V3 {
    let d = sub(target, from);
    let dist = norm(d);
    if dist < 1e-9 {
        return [0.0; 3];
    }
    let step = (vmax.min(gain * dist) * DT).max(MIN_STEP).min(dist);
    scale(d, step / dist)
}

/// The smallest step the demonstrators command towards a target (m): about 0.9 N of push at the
/// default stiffness, above what the arm's friction holds.
pub(crate) const MIN_STEP: f64 = 0.0006;

/// Height above the entry point from which every demonstrator starts its descent (m).
const HOVER: f64 = 0.03;

/// The approach to the hover point above `entry`: the step and whether it has been reached
/// (within 1 mm horizontally and 2 mm vertically).
pub(crate) fn approach(p: V3, entry: V3) -> ([f32; 7], bool) {
    let above = [entry[0], entry[1], entry[2] + HOVER];
    let arrived =
        (p[0] - above[0]).hypot(p[1] - above[1]) < 0.001 && (p[2] - above[2]).abs() < 0.002;
    (action(toward(p, above, 0.12, 3.0)), arrived)
}

/// One step of the descent onto `entry`: 30 mm/s down to 6 mm above it, then a careful
/// 6 mm/s, holding the horizontal position on the entry point.
pub(crate) fn descend(p: V3, entry: V3) -> [f32; 7] {
    let speed = if p[2] - entry[2] > 0.006 { 0.03 } else { 0.006 };
    let xy = toward([p[0], p[1], 0.0], [entry[0], entry[1], 0.0], 0.02, 4.0);
    action([xy[0], xy[1], -speed * DT])
}

/// An action from a displacement (no rotation, gripper 0).
pub(crate) fn action(dx: V3) -> [f32; 7] {
    [dx[0] as f32, dx[1] as f32, dx[2] as f32, 0.0, 0.0, 0.0, 0.0]
}
