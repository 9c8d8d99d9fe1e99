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
pub trait Demonstrator: Send {
    /// The next action for an observation, given the privileged goal.
    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7];
    /// Whether the demonstrator has reached its contact phase (pushing a part, pressing the
    /// button, wiping): what came before is approach, descent and search.
    fn pushing(&self) -> bool;
    /// Whether the demonstrator has felt the task done and let go (it only releases and holds
    /// from now on).
    fn released(&self) -> bool;
    /// The action the demonstrator meant on its last step, where what it executed was a slip
    /// ([`Slip`]); `None` when it executed what it meant. A recording keeps this one (DART).
    fn intended(&self) -> Option<[f32; 7]> {
        None
    }
    /// A labeller ([`relabeller_for`]) is told by the simulator, before each step, whether the
    /// tool works the object and whether the goal has been reached (the part seated, the
    /// button latched), and takes those for what it would otherwise judge from the window and
    /// the pose. Under another agent's commands the F/T stream shows falls the demonstrator's
    /// own smooth pushes never make (a policy's chunk boundaries), which its click rule would
    /// read as the seat; and a tip pressing a sprung lock down beside the keyway is as deep
    /// below the entry as one in it, which its depth rule would read as entered. The recording
    /// demonstrators ignore it.
    fn told(&mut self, _truth: Truth) {}
}

/// Ground truth a labelling demonstrator is told ([`Demonstrator::told`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Truth {
    /// The tool works the object now ([`crate::Task::engaged`]).
    pub engaged: bool,
    /// The goal has been reached ([`crate::Task::reached`]).
    pub reached: bool,
}

/// The demonstrator of a task, its perception error drawn from `seed`, without slips: the
/// force-reading reference that force-free agents are built on and measured against.
pub fn plain_demonstrator_for(task: TaskId, seed: u64) -> Box<dyn Demonstrator> {
    build(task, seed, Mode::Plain)
}

/// The demonstrator that records datasets: [`plain_demonstrator_for`]'s, with a [`Slip`] in
/// [`SLIP_SHARE`] of its key and button episodes (the same perception error and reaction time).
pub fn demonstrator_for(task: TaskId, seed: u64) -> Box<dyn Demonstrator> {
    build(task, seed, Mode::Record)
}

/// [`demonstrator_for`]'s, perceiving the object from afar displaced by an error of
/// `far_aim` (m, standard deviation per horizontal axis) that shrinks as it closes in
/// ([`FarAim`]); 0 (or anything not finite and positive) is [`demonstrator_for`]'s exactly.
/// Its other draws (perception error near the object, reaction time, slip) are the same for
/// the same seed.
pub fn demonstrator_aiming(task: TaskId, seed: u64, far_aim: f64) -> Box<dyn Demonstrator> {
    let inner = build(task, seed, Mode::Record);
    if !(far_aim.is_finite() && far_aim > 0.0) {
        return inner;
    }
    Box::new(FarAim::new(inner, seed, far_aim))
}

/// A recording demonstrator that sees the object from afar where it is not: a person aiming
/// from a distance misjudges the target by centimetres and corrects the aim as the arm closes
/// in, where the demonstrators otherwise fly straight at the place they perceive within 1-2
/// mm from the start. A policy localises the same way (the localisation probe: a median 8 mm
/// off in an episode's first frame, under 1 mm near the object), and from straight flights it
/// never sees a correction; these flights show one in every episode. The inner demonstrator
/// is handed the goal shifted horizontally by `far` times [`far_share`] of the arm's
/// horizontal distance from the true entry point, so the shift is gone before the hover point
/// (within 5 mm) and everything after it is the inner demonstrator's own.
pub struct FarAim {
    inner: Box<dyn Demonstrator>,
    /// The error from afar (m, horizontal).
    far: V3,
}

impl FarAim {
    /// Wrap `inner`, the error drawn from `seed` (a stream of its own: the inner
    /// demonstrator's draws are unchanged) with `sigma` (m) per horizontal axis, clipped at
    /// 3 `sigma` (a `sigma` not finite and positive draws no error).
    pub fn new(inner: Box<dyn Demonstrator>, seed: u64, sigma: f64) -> Self {
        let sigma = if sigma.is_finite() {
            sigma.max(0.0)
        } else {
            0.0
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6661_725f_6169_6d00);
        let h = Normal::new(0.0, sigma).expect("a finite, non-negative sigma");
        let e = [h.sample(&mut rng), h.sample(&mut rng), 0.0];
        let n = norm(e);
        let far = if n > 3.0 * sigma {
            scale(e, 3.0 * sigma / n)
        } else {
            e
        };
        Self { inner, far }
    }

    /// The error from afar (m).
    pub fn far(&self) -> V3 {
        self.far
    }
}

/// How much of the error from afar a demonstrator still has at horizontal distance `d` (m)
/// from the true entry point: all of it beyond 30 mm, none within 5 mm, linear between (the
/// localisation probe: a median 4.7 mm off at over 20 mm, 8 mm in an episode's first frame).
pub fn far_share(d: f64) -> f64 {
    ((d - 0.005) / 0.025).clamp(0.0, 1.0)
}

impl Demonstrator for FarAim {
    fn act(&mut self, obs: &Observation, goal: &Goal) -> [f32; 7] {
        let p = tcp(obs);
        let d = (p[0] - goal.entry[0]).hypot(p[1] - goal.entry[1]);
        let k = far_share(d);
        if k == 0.0 {
            return self.inner.act(obs, goal);
        }
        let shift = scale(self.far, k);
        let shifted = Goal {
            entry: crate::math::add(goal.entry, shift),
            path: goal
                .path
                .iter()
                .map(|&q| crate::math::add(q, shift))
                .collect(),
        };
        self.inner.act(obs, &shifted)
    }

    fn pushing(&self) -> bool {
        self.inner.pushing()
    }

    fn released(&self) -> bool {
        self.inner.released()
    }

    fn intended(&self) -> Option<[f32; 7]> {
        self.inner.intended()
    }

    fn told(&mut self, truth: Truth) {
        self.inner.told(truth)
    }
}

/// The demonstrator as a labeller of another agent's episode (DAgger: Ross, Gordon and
/// Bagnell, "A Reduction of Imitation Learning and Structured Prediction to No-Regret Online
/// Learning", AISTATS 2011): fed every observation of a rollout that a policy drives, it says
/// what it would do there. It is [`plain_demonstrator_for`]'s, with four changes for states it
/// did not bring about:
/// - it knows where the object is (no perception error): a policy that came down beside its
///   own estimate, in the right place, would otherwise be told to go back up to the estimate's
///   hover point, and one that is off is told the way to the object itself;
/// - it reacts to a felt event at once: the recordings' reaction time
///   ([`REACTION_STEPS`]) is a person's, and a label should say what is right on that step;
/// - it takes the hover point as passed once the arm is within [`FOLLOW_RADIUS`] of it
///   horizontally and no more than 2 mm above it, wherever it came from: a policy may descend
///   without hovering, or be searching on the rim or already in the hole, where the descent's
///   rules (contact, depth) take over; the recording demonstrator always comes down onto the
///   hover point from above, within 1 mm;
/// - the seat or the latch, and whether the tip is in the hole, are what the simulator says
///   ([`Demonstrator::told`]), not what its rules read from the F/T window and the depth.
pub fn relabeller_for(task: TaskId, seed: u64) -> Box<dyn Demonstrator> {
    build(task, seed, Mode::Label)
}

/// What a demonstrator is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Recording datasets: with slips.
    Record,
    /// The force-reading reference: no slips.
    Plain,
    /// Labelling a policy's rollout: no slips, no reaction time, following the arm.
    Label,
}

fn build(task: TaskId, seed: u64, mode: Mode) -> Box<dyn Demonstrator> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6578_7065_7274);
    let drawn = perception_error(&mut rng);
    let err = if mode == Mode::Label { [0.0; 3] } else { drawn };
    let delay = rng.random_range(REACTION_STEPS.0..=REACTION_STEPS.1);
    let reaction = Reaction::new(if mode == Mode::Label { 0 } else { delay });
    let slip = Slip::draw(&mut rng, task).filter(|_| mode == Mode::Record);
    let follow = mode == Mode::Label;
    match task {
        TaskId::Plug | TaskId::Usb => Box::new(insert::InsertDemonstrator::new(
            err,
            insert::Style::FrictionFit,
            reaction,
            None,
            follow,
        )),
        TaskId::Key => Box::new(insert::InsertDemonstrator::new(
            err,
            insert::Style::ClickSeat,
            reaction,
            slip,
            follow,
        )),
        TaskId::Button => Box::new(button::ButtonDemonstrator::new(err, reaction, slip, follow)),
        TaskId::Erase => Box::new(erase::EraseDemonstrator::new(err, follow)),
    }
}

/// Share of key and button demonstrations with a slip.
pub const SLIP_SHARE: f64 = 0.5;

/// A slip of the demonstrator's hand in the middle of a push, before the seat or the latch is
/// felt: it lets go (lifts for `lift` steps, then holds still for `pause`), then pushes on as
/// hard as before (the key at once; the button after coming down onto its cap again, its press
/// built back up four times as fast as at first), which is what a teleoperating person does
/// who thought for an instant that the part had gone home. The recording keeps what the
/// demonstrator means to do on those steps (push on; come down onto the cap), not the slip:
/// this is DART (Laskey et al., "DART: Noise Injection for
/// Robust Imitation Learning", CoRL 2017), perturbations executed and the supervisor's own
/// actions recorded. Without it no demonstration ever stood off a part that is not home, so a
/// learned policy that let go too early met states no demonstration held: deep in the lock,
/// no force, the key not seated. Its F/T history then said "released", and it pushed no more
/// than its own sensor reading, 0.3-0.5 N against tumblers of 2-5 N, until the time ran out
/// (22 of FACT's 40 key rollouts at 2000 post-training steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slip {
    /// Push steps once the key slides under load before the slip (2-14, so it comes at least
    /// 2 mm short of the shallowest seat); the button's press slips after three times as many
    /// (6-42 of its 22-75 steps of rising force).
    pub after: u32,
    /// Steps of lifting off (1.5-2 mm each): 1-3 on the button, 1 on the key.
    pub lift: u32,
    /// Steps of holding still after the lift: 2-10 on the button, 1 on the key (its lock jams
    /// on a release of 0.3 s, so its slips are dips in the push).
    pub pause: u32,
}

impl Slip {
    /// With probability [`SLIP_SHARE`] on key and button, a slip at a uniform point of the push;
    /// draws the same numbers from `rng` for every task, so what follows it does not change.
    fn draw(rng: &mut ChaCha8Rng, task: TaskId) -> Option<Slip> {
        let happens = rng.random_bool(SLIP_SHARE);
        let slip = Slip {
            after: rng.random_range(2..=14),
            lift: rng.random_range(1..=3),
            pause: rng.random_range(2..=10),
        };
        // The lock jams on a release of 0.3 s before its seat (`InsertionSpec::jam_on_release`):
        // the key's slips are a dip in the push (one step up, one still, then on), never a
        // release.
        let slip = if task == TaskId::Key {
            Slip {
                lift: 1,
                pause: 1,
                ..slip
            }
        } else {
            slip
        };
        (happens && matches!(task, TaskId::Key | TaskId::Button)).then_some(slip)
    }

    /// The executed translation on step `k` of the slip (from 0) for a lift of `up` m per step,
    /// or `None` once it is over.
    pub(crate) fn step(&self, k: u32, up: f64) -> Option<V3> {
        if k < self.lift {
            Some([0.0, 0.0, up])
        } else if k < self.lift + self.pause {
            Some([0.0; 3])
        } else {
            None
        }
    }
}

/// A teleoperating person's reaction time to a felt event, in 15 Hz steps after the step whose
/// F/T window shows it, uniform per episode: 1 to 8 steps (67-533 ms after that step, up to
/// 600 ms after the event itself, which may fall anywhere in its window). Simple reaction to
/// touch is 150-250 ms; a haptic teleoperation rig adds its force-feedback and command
/// latency (tens to a few hundred ms), and a decision to stop takes longer than a simple
/// reaction. The demonstrators keep doing what they did until then. Without a delay every
/// demonstration released on the very step its window showed the seat, so a learned policy
/// never saw an event in its F/T history while it was still pushing. With 1 to 3 steps (the
/// first choice), no demonstration frame pushed on with the event more than 3 windows back,
/// while a policy that executes 8 actions of each chunk before it replans meets the event up
/// to 8 windows back at its first replan after it. FACT's history path then moved its actions
/// less than its current window did (`fact probe force`: 0.20 mm against 0.76 mm); with 1 to
/// 8 its share doubled (0.38 mm against 0.74 mm) at the same seeds and sizes, though on the
/// key FACT stayed close to pi0.5 + LN (63 and 57 of 160 rollouts).
pub(crate) const REACTION_STEPS: (u32, u32) = (1, 8);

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

    /// Whether an event has been felt and the response is still to come or under way.
    pub(crate) fn felt(&self) -> bool {
        self.left.is_some()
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

/// The largest fall of `fz` into the current window: the highest sample minus the lowest one
/// after it (N), the highest taken over the window and the last [`TAIL`] samples of the one
/// before, so that a click that begins at the end of one window and bottoms out in the next
/// is felt (within either window alone it shows as two small falls). A click shows as a fall;
/// a steady or rising push as none. A previous window of exact zeros (the blinded observation
/// of a force-free agent) is not read.
pub(crate) fn window_fall(obs: &Observation) -> f64 {
    let peak = obs
        .history
        .last()
        .filter(|w| w.0.iter().any(|&v| v != 0.0))
        .map_or(f64::NEG_INFINITY, |prev| {
            (WINDOW_LEN - TAIL..WINDOW_LEN)
                .map(|i| prev.0[i * WRENCH_DIM + 2] as f64)
                .fold(f64::NEG_INFINITY, f64::max)
        });
    obs.wrench.largest_fall(2, peak)
}

/// Samples of the previous window a fall may start in: 15 ms at 400 Hz, longer than the
/// click's few milliseconds and shorter than the steps of a push.
const TAIL: usize = 6;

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

/// How far from the hover point horizontally a labeller takes it as passed (m): the search's
/// reach (its spiral's 4 mm, less the clearance), so an arm on the rim or in the hole is one
/// the descent's rules take over.
pub(crate) const FOLLOW_RADIUS: f64 = 0.003;

/// The approach to the hover point above `entry`: the step and whether it has been reached
/// (within 1 mm horizontally and 2 mm vertically). `follow` (a labeller): an arm below the
/// hover point is not sent back up to it (no recording ever rises there, so such a label says
/// something the demonstrations contradict) but moved level towards the entry's axis, and it
/// has arrived once within [`FOLLOW_RADIUS`] of that axis.
pub(crate) fn approach(p: V3, entry: V3, follow: bool) -> ([f32; 7], bool) {
    let above = [entry[0], entry[1], entry[2] + HOVER];
    let dz = p[2] - above[2];
    let off = (p[0] - above[0]).hypot(p[1] - above[1]);
    if follow && dz < 0.002 {
        let level = [entry[0], entry[1], p[2]];
        return (action(toward(p, level, 0.12, 3.0)), off < FOLLOW_RADIUS);
    }
    let arrived = off < 0.001 && dz.abs() < 0.002;
    (action(toward(p, above, 0.12, 3.0)), arrived)
}

/// [`approach`] in a demonstrator's phase machine: the step, with `phase` set to `next` once
/// the hover point is reached.
pub(crate) fn approach_then<P>(phase: &mut P, next: P, p: V3, entry: V3, follow: bool) -> [f32; 7] {
    let (a, arrived) = approach(p, entry, follow);
    if arrived {
        *phase = next;
    }
    a
}

/// Push (N) at which a descent onto a surface has touched it.
const TOUCH_FORCE: f64 = 0.3;

/// [`descend`] until the push `f` shows the touch, then `phase` becomes `next` and the step
/// is a still one.
pub(crate) fn descend_until_touch<P>(phase: &mut P, next: P, f: f64, p: V3, entry: V3) -> [f32; 7] {
    if f > TOUCH_FORCE {
        *phase = next;
        return action([0.0; 3]);
    }
    descend(p, entry)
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

#[cfg(test)]
mod tests {
    use super::*;

    fn obs_with(prev: &[f32], now: &[f32]) -> Observation {
        let mut o = Observation::blank(0, 1, 3, "x");
        let window = |fz: &[f32]| {
            let mut w = fact_core::ForceWindow::zeros();
            for (i, &v) in fz.iter().enumerate() {
                w.0[i * WRENCH_DIM + 2] = v;
            }
            w
        };
        o.push_window(window(prev));
        o.push_window(window(now));
        o
    }

    #[test]
    fn a_labeller_takes_the_hover_point_as_passed_from_below_and_a_recorder_does_not() {
        let entry = [0.5, 0.0, 0.05];
        let hover = entry[2] + HOVER;
        // Half a millimetre off horizontally, at the hover height: both have arrived.
        assert!(approach([0.5005, 0.0, hover], entry, false).1);
        assert!(approach([0.5005, 0.0, hover], entry, true).1);
        // 1 cm below it, or 2.5 mm off on the rim, where a policy may be: only the labeller
        // follows.
        assert!(!approach([0.5005, 0.0, hover - 0.01], entry, false).1);
        assert!(approach([0.5005, 0.0, hover - 0.01], entry, true).1);
        assert!(!approach([0.5, 0.0025, entry[2]], entry, false).1);
        assert!(approach([0.5, 0.0025, entry[2]], entry, true).1);
        // Still above it, or 4 mm off horizontally: neither.
        for follow in [false, true] {
            assert!(!approach([0.5005, 0.0, hover + 0.003], entry, follow).1);
            assert!(!approach([0.504, 0.0, hover - 0.01], entry, follow).1);
        }
        // 4 mm off and below the hover point: the recorder goes back up to it, the labeller
        // moves level towards the entry's axis.
        let low = [0.504, 0.0, hover - 0.01];
        let (rec, _) = approach(low, entry, false);
        let (lab, _) = approach(low, entry, true);
        assert!(rec[2] > 0.0 && rec[0] < 0.0, "{rec:?}");
        assert!(lab[2] == 0.0 && lab[0] < 0.0, "{lab:?}");
    }

    #[test]
    fn a_click_across_two_windows_is_one_fall_and_a_blinded_history_is_not_read() {
        // A steady 3 N push whose click begins in the last samples of the previous window and
        // bottoms out (1.9 N) at the start of this one, then recovers.
        let mut prev = vec![3.0; WINDOW_LEN];
        prev[WINDOW_LEN - 1] = 2.6;
        let mut now = vec![2.9; WINDOW_LEN];
        now[0] = 1.9;
        now[1] = 2.4;
        let o = obs_with(&prev, &now);
        assert!((window_fall(&o) - 1.1).abs() < 1e-5, "{}", window_fall(&o));
        // Within the current window alone the fall is 0: the lowest sample comes first.
        let blind = obs_with(&[0.0; WINDOW_LEN], &now);
        assert_eq!(window_fall(&blind), 0.0);
        // A fall long before the window's end is not carried over.
        let mut early = vec![3.0; WINDOW_LEN];
        early[..WINDOW_LEN - TAIL].fill(5.0);
        let o = obs_with(&early, &[3.0; WINDOW_LEN]);
        assert_eq!(window_fall(&o), 0.0);
    }
}
