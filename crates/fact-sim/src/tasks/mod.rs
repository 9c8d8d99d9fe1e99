//! The five contact-rich tasks of the paper, one file each, behind [`Task`]. Each task builds
//! its objects as MJCF, runs its mechanism (friction fits, springs, latches, ink) at 1 kHz, and
//! judges the episode from ground truth: success, or a failure label.

mod button;
mod erase;
mod geometry;
mod insertion;
mod key;
mod mechanism;
mod plug;
mod usb;

use std::ops::Range;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use fact_core::TaskId;
use fact_mujoco::{Data, Model};

use crate::SimError;
use crate::math::V3;
use crate::robot::Tool;

pub use geometry::Rect;
pub(crate) use mechanism::StickSlip;

/// Why a rollout failed (the paper's diagnosis plus the two trivial cases).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureMode {
    /// Misaligned at entry: pressed on the rim or never entered.
    Precision,
    /// Entered or touched but under-inserted, over-pushed, over-forced, or not latched.
    Force,
    /// Never reached contact with the object (it may have pressed on the table beside it).
    Approach,
    /// Ran out of time for another reason.
    Timeout,
}

impl FailureMode {
    /// The label's name.
    pub fn name(self) -> &'static str {
        match self {
            FailureMode::Precision => "precision",
            FailureMode::Force => "force",
            FailureMode::Approach => "approach",
            FailureMode::Timeout => "timeout",
        }
    }
}

/// Where an episode stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Still going.
    Running,
    /// The task was achieved.
    Success,
    /// The task failed for this reason.
    Failed(FailureMode),
}

impl Status {
    /// Whether the episode is over.
    pub fn done(self) -> bool {
        !matches!(self, Status::Running)
    }
}

/// What touched the tool in the last physics step.
#[derive(Debug, Clone, Default)]
pub struct ToolContact {
    /// Total contact force on the tool (N, world frame).
    pub force: V3,
    /// The contact force's magnitude low-passed with a 100 ms time constant (N): what force
    /// limits are judged on, so the impact spike of the stiff contact model when the tool taps
    /// a surface does not count as damage while a sustained push does.
    pub sustained: f64,
    /// The non-tool geoms in contact with the tool.
    pub geoms: Vec<usize>,
}

impl ToolContact {
    /// Magnitude of the contact force (N).
    pub fn magnitude(&self) -> f64 {
        crate::math::norm(self.force)
    }

    /// Whether any of the given geoms touches the tool.
    pub fn touches(&self, geoms: &Range<usize>) -> bool {
        self.geoms.iter().any(|g| geoms.contains(g))
    }
}

/// How long the push on a finished part (latched button, seated key) has stayed released: the
/// task succeeds once the contact force stayed below `force` for `time` seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Release {
    force: f64,
    time: f64,
    held: f64,
}

impl Release {
    /// Released means under `force` (N) for `time` (s).
    pub(crate) fn new(force: f64, time: f64) -> Self {
        Self {
            force,
            time,
            held: 0.0,
        }
    }

    /// Advances by one physics step with contact force `f`; true once released long enough.
    pub(crate) fn update(&mut self, f: f64, dt: f64) -> bool {
        self.held = if f < self.force { self.held + dt } else { 0.0 };
        self.held >= self.time
    }
}

/// The label of a failed rollout (out of time, or a push past the limit), from how far it got:
/// never touched the task's object (`approach`: it pressed on the table beside it, or stopped
/// short: a failure to find the object), touched it but never engaged the part (`precision`:
/// pressed on the rim or the housing, missed the hole or the cap), or engaged it without
/// finishing (`force`: under-inserted, not latched, or pushed through the limit on the part).
pub(crate) fn failure_label(touched: bool, engaged: bool) -> FailureMode {
    match (touched, engaged) {
        (false, _) => FailureMode::Approach,
        (true, false) => FailureMode::Precision,
        (true, true) => FailureMode::Force,
    }
}

/// What a demonstrator may know that a policy does not: the task geometry's ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Goal {
    /// Where the tool centre point meets the object: hole centre at the fixture's top, the
    /// button cap's top centre, or the start of the mark (m, world).
    pub entry: V3,
    /// Further waypoints on the surface (the mark's far end for erasing), m, world.
    pub path: Vec<V3>,
}

/// A task instance for one episode.
pub trait Task: Send {
    /// Which task.
    fn id(&self) -> TaskId;
    /// The tool the arm holds.
    fn tool(&self) -> Tool;
    /// The task's objects as MJCF worldbody content, at this episode's layout.
    fn objects_xml(&self) -> String;
    /// Resolves ids in the compiled model.
    fn bind(&mut self, model: &Model) -> Result<(), SimError>;
    /// Before each physics step's force stage: apply the mechanism's forces.
    fn before_step(&mut self, _data: &mut Data) {}
    /// After each physics step: update ground truth from the new state and the tool's contacts.
    fn after_step(&mut self, data: &Data, contact: &ToolContact, tcp: V3, dt: f64);
    /// The episode's status so far.
    fn status(&self) -> Status;
    /// The label of a rollout that ran out of time.
    fn timeout_failure(&self) -> FailureMode;
    /// Privileged goal for the demonstrator.
    fn goal(&self) -> &Goal;
    /// Task progress in [0, 1] (insertion depth, latch, share erased), for logs.
    fn progress(&self) -> f64;
    /// Whether the goal has been reached and only the release is left (the part seated, the
    /// button latched; never for erasing): what a labelling demonstrator is told.
    fn reached(&self) -> bool {
        false
    }
    /// Whether the tool works the object now: the tip in the hole (insertion), on the cap
    /// (button); never for erasing. What a labelling demonstrator is told, and where a DAgger
    /// recording starts.
    fn engaged(&self) -> bool {
        false
    }
    /// A colour override for a geom at a hit point (the mark's ink).
    fn shade(&self, _geom: usize, _point: V3) -> Option<[f32; 3]> {
        None
    }
    /// Gaussian blur applied to this task's images (pixels; the key task uses 2).
    fn blur_sigma(&self) -> f64 {
        0.0
    }
}

/// Where objects are placed: uniform over a rectangle in front of the robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Centre (m, base frame).
    pub center: [f64; 2],
    /// Side lengths along x and y (m).
    pub size: [f64; 2],
}

impl Default for Workspace {
    /// The paper's randomisation: the object uniform over a 32 x 20 cm area in front of the
    /// robot (x in [0.40, 0.60] m, y in [-0.16, 0.16] m).
    fn default() -> Self {
        Self {
            center: [0.5, 0.0],
            size: [0.20, 0.32],
        }
    }
}

impl Workspace {
    /// Checks the rectangle stays within the reach the fixtures were laid out for.
    pub fn validate(&self) -> Result<(), SimError> {
        let ok = (0..2).all(|i| self.size[i] >= 0.0 && self.size[i].is_finite())
            && self.center[0] - self.size[0] / 2.0 >= 0.38 - 1e-9
            && self.center[0] + self.size[0] / 2.0 <= 0.62 + 1e-9
            && self.center[1].abs() + self.size[1] / 2.0 <= 0.18 + 1e-9;
        if ok {
            Ok(())
        } else {
            Err(SimError::Config {
                field: "workspace",
                value: format!("{self:?}"),
                reason: "must lie within x in [0.38, 0.62] m, |y| <= 0.18 m".into(),
            })
        }
    }
}

/// An object position uniform over the workspace.
pub fn sample_target(rng: &mut ChaCha8Rng, ws: &Workspace) -> [f64; 2] {
    let u: f64 = rng.random_range(-0.5..0.5);
    let v: f64 = rng.random_range(-0.5..0.5);
    [ws.center[0] + u * ws.size[0], ws.center[1] + v * ws.size[1]]
}

/// The lowest force that can break a task's part or fixture in any episode (N, sustained over
/// the 100 ms low-pass): the key's lock 15 N (pushed through its seat's overtravel it breaks at
/// any force), the plug's socket and the USB port 3 N above
/// their lowest fit friction (9 and 7 N), the button 1.5 N above its lowest threshold (5.5 N), the
/// whiteboard 20 N.
pub fn min_break_force(task: TaskId) -> f64 {
    match task {
        TaskId::Key => key::BREAK_FORCE,
        TaskId::Plug => plug::FRICTION.0 + plug::BREAK_MARGIN.0,
        TaskId::Usb => usb::FRICTION.0 + usb::BREAK_MARGIN.0,
        TaskId::Button => button::THRESHOLD.0 + button::BREAK_MARGIN.0,
        TaskId::Erase => erase::FORCE_HIGH,
    }
}

/// A task for one episode, its layout and hidden parameters drawn from `rng`.
pub fn make_task(id: TaskId, rng: &mut ChaCha8Rng, ws: &Workspace) -> Box<dyn Task> {
    match id {
        TaskId::Plug => Box::new(plug::sample(rng, ws)),
        TaskId::Usb => Box::new(usb::sample(rng, ws)),
        TaskId::Button => Box::new(button::Button::sample(rng, ws)),
        TaskId::Erase => Box::new(erase::Erase::sample(rng, ws)),
        TaskId::Key => Box::new(key::sample(rng, ws)),
    }
}

/// The geoms of a named body; an error names a body without any.
pub(crate) fn body_geoms(model: &Model, body: &str) -> Result<Range<usize>, SimError> {
    let geoms = model.body_geoms(model.id(fact_mujoco::ObjKind::Body, body)?);
    if geoms.is_empty() {
        return Err(SimError::Scene(format!("body {body} has no geoms")));
    }
    Ok(geoms)
}
