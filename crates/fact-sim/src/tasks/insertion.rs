//! Shared mechanics of the three insertion tasks (plug, USB, key): a fixture with holes in its
//! top plate, and below them a clamp on a slide joint whose joint friction is the friction fit
//! (a hidden force per episode) and whose travel ends in a hard stop at the seating depth.
//! Everything is MuJoCo contact and joint dynamics; the task only reads the state.

use std::fmt::Write as _;
use std::ops::Range;

use fact_core::TaskId;
use fact_mujoco::{Data, Model, ObjKind};

use super::geometry::{Rect, box_geom, housing};
use super::mechanism::{MOUNT_LIFT, Mount, StickSlip, Stop};
use super::{FailureMode, Goal, Release, Status, Task, ToolContact, body_geoms, failure_label};
use crate::SimError;
use crate::math::V3;
use crate::robot::Tool;

/// The geometry and hidden parameters of one insertion fixture.
#[derive(Debug, Clone)]
pub struct InsertionSpec {
    /// Which task this fixture is (its name prefixes the MJCF names).
    pub task: TaskId,
    /// The held part.
    pub tool: Tool,
    /// Footprint of the fixture (its frame).
    pub outer: Rect,
    /// The holes in the top plate.
    pub holes: Vec<Rect>,
    /// Height of the fixture's top face above the table (m).
    pub top: f64,
    /// Thickness of the top plate: the insertion depth at which the tip meets the clamp (m).
    pub plate: f64,
    /// Clamp travel to the hard stop (m).
    pub travel: f64,
    /// Friction-fit force: the clamp's joint friction (N).
    pub friction: f64,
    /// Stiffness of the hard stop at the end of the travel (N/m).
    pub stop_stiffness: f64,
    /// Stiffness of the spring the fixture is mounted on (N/m); `None`: bolted to the table.
    pub mount: Option<f64>,
    /// The seat at `travel` is a click, not a stop: the friction gives way for
    /// [`CLICK_GIVE`] and resumes, the part slides on through an overtravel of this length
    /// (m), and a part pushed through all of it is over-inserted (the lock breaks). `None`:
    /// the seat is a stiff stop.
    pub seat_click: Option<f64>,
    /// Contact force above which the part or fixture is damaged (N).
    pub break_force: f64,
    /// Whether success needs the push to stop after seating (key) rather than seating alone.
    pub release_to_succeed: bool,
    /// Whether a release part-way jams the part (key): once the clamp has moved
    /// [`JAM_TRAVEL`], letting go before the seat (the same release test as success's) fails
    /// the rollout, so every release is final and the push must be one stroke.
    pub jam_on_release: bool,
    /// Fixture colour.
    pub rgba: &'static str,
    /// Gaussian blur of the task's images (pixels).
    pub blur: f64,
}

/// One episode of an insertion task.
#[derive(Debug, Clone)]
pub struct Insertion {
    spec: InsertionSpec,
    pos: [f64; 2],
    goal: Goal,
    clamp_qpos: usize,
    clamp_dof: usize,
    fit: StickSlip,
    stop: Stop,
    mount: Option<Mount>,
    lift: f64,
    fixture_geoms: Range<usize>,
    clamp_geoms: Range<usize>,
    touched: bool,
    entered: bool,
    /// The tip is in the hole now (more than 2 mm below the plate's top, within 3 mm of the
    /// axis).
    inside: bool,
    seated: bool,
    release: Release,
    /// The release test before the seat, for parts that jam (`jam_on_release`).
    early: Release,
    progress: f64,
    status: Status,
}

/// Stiffness of the friction fit's stick phase (N/m), see [`StickSlip`].
const CLAMP_STIFFNESS: f64 = 20_000.0;
/// Effective mass of the clamp (kg): the stick phase rings at about 70 Hz.
const CLAMP_INERTIA: f64 = 0.1;
/// Damping of the stick phase (N s/m), half of critical.
const CLAMP_DAMPING: f64 = 45.0;

/// How far the friction gives way at a clicking seat (m).
pub const CLICK_GIVE: f64 = 0.00015;

/// Stiffness of a seat's hard stop (N/m).
pub const SEAT_STIFFNESS: f64 = 50_000.0;

/// Seated once the clamp is within this distance of its hard stop (m).
const SEAT_TOLERANCE: f64 = 0.0005;
/// Clamp travel from which a release before the seat jams a part with `jam_on_release` (m):
/// the blade has passed the first tumbler.
pub const JAM_TRAVEL: f64 = 0.0005;
/// Below this contact force the push counts as released (N).
const RELEASED_FORCE: f64 = 1.0;
/// How long the release must last (s).
const RELEASE_TIME: f64 = 0.3;

impl Insertion {
    /// An episode with the fixture centred at `pos` (x, y on the table).
    pub fn new(spec: InsertionSpec, pos: [f64; 2]) -> Self {
        let lift = if spec.mount.is_some() {
            MOUNT_LIFT
        } else {
            0.0
        };
        let goal = Goal {
            entry: [pos[0], pos[1], spec.top + lift],
            path: Vec::new(),
        };
        // The stop's damping: half of critical on the clamp's inertia.
        let stop = Stop {
            at: spec.travel + spec.seat_click.map_or(0.0, |o| o + 0.001),
            stiffness: spec.stop_stiffness,
            damping: (spec.stop_stiffness * CLAMP_INERTIA).sqrt(),
        };
        Self {
            fit: StickSlip::new(spec.friction, CLAMP_STIFFNESS, CLAMP_DAMPING),
            stop,
            mount: spec.mount.map(Mount::new),
            lift,
            spec,
            pos,
            goal,
            clamp_qpos: 0,
            clamp_dof: 0,
            fixture_geoms: 0..0,
            clamp_geoms: 0..0,
            touched: false,
            entered: false,
            inside: false,
            seated: false,
            release: Release::new(RELEASED_FORCE, RELEASE_TIME),
            early: Release::new(RELEASED_FORCE, RELEASE_TIME),
            progress: 0.0,
            status: Status::Running,
        }
    }
}

impl Task for Insertion {
    fn id(&self) -> TaskId {
        self.spec.task
    }

    fn tool(&self) -> Tool {
        self.spec.tool.clone()
    }

    /// The fixture as MJCF.
    fn objects_xml(&self) -> String {
        let s = &self.spec;
        let n = s.task.name();
        let clamp_h = 0.003;
        let z_plate = s.top - s.plate;
        let z_cavity = z_plate - s.travel - clamp_h - 0.002;
        let clamp = Rect::bounding(&s.holes, 0.002);
        let mut x = String::new();
        let _ = write!(
            x,
            "<body name=\"{n}_fixture\" pos=\"{} {} {}\">",
            self.pos[0], self.pos[1], self.lift
        );
        // The cavity below the plate is 1 mm clear of the clamp.
        let cavity = Rect::bounding(&[clamp], 0.001);
        if self.mount.is_some() {
            // On its spring the fixture floats above the table; a post (visual only) shows
            // what it stands on.
            x.push_str(&Mount::joint_xml(&format!("{n}_mount")));
            let post = Rect::bounding(&[s.outer], -0.004);
            let (px, py) = (
                (post.cx - post.hx, post.cx + post.hx),
                (post.cy - post.hy, post.cy + post.hy),
            );
            x.push_str(&box_geom(
                "visual",
                "0.2 0.2 0.22 1",
                px,
                py,
                (-self.lift, 0.0),
            ));
        }
        x.push_str(&housing(
            "fixture",
            s.rgba,
            s.outer,
            cavity,
            &s.holes,
            [z_cavity, z_plate, s.top],
        ));
        let _ = write!(
            x,
            "<body name=\"{n}_clamp\" pos=\"0 0 {}\">\
             <joint name=\"{n}_clamp\" type=\"slide\" axis=\"0 0 -1\" range=\"0 {}\" damping=\"0\" armature=\"{CLAMP_INERTIA}\"/>",
            z_plate - 0.5 * clamp_h,
            // The stop is a stiff spring; the joint's own limit is a backstop.
            self.stop.at + 0.002,
        );
        x.push_str(
            &clamp
                .box_geom("moving", "0.55 0.45 0.2 1", (-0.5 * clamp_h, 0.5 * clamp_h))
                .replace("/>", " mass=\"0.01\"/>"),
        );
        x.push_str("</body></body>");
        x
    }

    /// Resolves ids.
    fn bind(&mut self, model: &Model) -> Result<(), SimError> {
        let n = self.spec.task.name();
        let j = model.id(ObjKind::Joint, &format!("{n}_clamp"))?;
        self.clamp_qpos = model.joint_qpos_adr(j);
        self.clamp_dof = model.joint_dof_adr(j);
        self.fixture_geoms = body_geoms(model, &format!("{n}_fixture"))?;
        self.clamp_geoms = body_geoms(model, &format!("{n}_clamp"))?;
        if let Some(m) = self.mount.as_mut() {
            m.bind(model, &format!("{n}_mount"))?;
        }
        Ok(())
    }

    /// The friction fit (stick-slip, giving way at a clicking seat), the hard stop and the
    /// mount's spring.
    fn before_step(&mut self, data: &mut Data) {
        let q = data.qpos()[self.clamp_qpos];
        let qd = data.qvel()[self.clamp_dof];
        let clicking = self.spec.seat_click.is_some()
            && (self.spec.travel..self.spec.travel + CLICK_GIVE).contains(&q);
        self.fit.level = if clicking { 0.0 } else { self.spec.friction };
        let f = self.fit.force(q, qd) + self.stop.force(q, qd);
        data.qfrc_applied_mut()[self.clamp_dof] = f;
        if let Some(m) = &self.mount {
            m.apply(data);
        }
    }

    /// Ground truth after a physics step.
    fn after_step(&mut self, data: &Data, contact: &ToolContact, tcp: V3, dt: f64) {
        if self.status.done() {
            return;
        }
        let f = contact.magnitude();
        if contact.touches(&self.fixture_geoms) || contact.touches(&self.clamp_geoms) {
            self.touched = true;
        }
        // Below the plate's top and over the hole (within 3 mm of its axis): the tip cannot be
        // there without being in the hole. Beside the fixture the depth means nothing.
        let off =
            ((tcp[0] - self.goal.entry[0]).powi(2) + (tcp[1] - self.goal.entry[1]).powi(2)).sqrt();
        let sunk = self.mount.as_ref().map_or(0.0, |m| m.offset(data));
        let depth = if off < ENTRY_RADIUS {
            self.goal.entry[2] - sunk - tcp[2]
        } else {
            0.0
        };
        self.inside = depth > 0.002;
        if self.inside {
            self.entered = true;
        }
        let q = data.qpos()[self.clamp_qpos];
        self.progress = (depth.max(0.0) / (self.spec.plate + self.spec.travel)).min(1.0);
        let tolerance = if self.spec.seat_click.is_some() {
            0.0
        } else {
            SEAT_TOLERANCE
        };
        if q >= self.spec.travel - tolerance {
            self.seated = true;
        }
        let over = self
            .spec
            .seat_click
            .is_some_and(|o| q >= self.spec.travel + o);
        if over || contact.sustained > self.spec.break_force {
            self.status = Status::Failed(failure_label(self.touched, self.entered));
            return;
        }
        // A part that jams fails on a release between its first tumbler and its seat.
        if self.spec.jam_on_release && !self.seated && q >= JAM_TRAVEL && self.early.update(f, dt) {
            self.status = Status::Failed(failure_label(self.touched, self.entered));
            return;
        }
        // Friction-fit parts succeed on seating; the key also needs the push to stop.
        if self.seated && (!self.spec.release_to_succeed || self.release.update(f, dt)) {
            self.status = Status::Success;
        }
    }

    /// The status.
    fn status(&self) -> Status {
        self.status
    }

    /// Label at timeout: never touched, never entered, or entered but not seated (or seated
    /// and never released).
    fn timeout_failure(&self) -> FailureMode {
        failure_label(self.touched, self.entered)
    }

    /// The goal.
    fn goal(&self) -> &Goal {
        &self.goal
    }

    /// Insertion depth as a share of the full depth.
    fn progress(&self) -> f64 {
        self.progress
    }

    fn reached(&self) -> bool {
        self.seated
    }

    fn engaged(&self) -> bool {
        self.inside
    }

    fn blur_sigma(&self) -> f64 {
        self.spec.blur
    }
}

/// How far from the hole's axis the tip may be and still count as in the hole (m).
const ENTRY_RADIUS: f64 = 0.003;

/// The shared adaptor between the sensor and every part (for the wrist camera's clearance):
/// a 4 cm cylinder.
pub const ADAPTOR: &str = "<geom class=\"tool\" type=\"cylinder\" size=\"0.015 0.02\" pos=\"0 0 0.02\" mass=\"0.08\" rgba=\"0.3 0.3 0.32 1\"/>";
