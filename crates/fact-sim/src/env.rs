//! The environment: a seeded episode of one task on the FR3, stepped at the policy's 15 Hz.
//! Each step runs the 1 kHz controller and physics, samples the F/T sensor at 400 Hz, renders
//! both cameras and returns the next [`Observation`] and the episode's [`Status`].

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use fact_core::{
    CONTROL_HZ, FT_HZ, ForceWindow, HISTORY_LEN, Image, Observation, POLICY_HZ, TaskId,
};
use fact_mujoco::{Data, Model};

use crate::SimError;
use crate::control::{ControlConfig, Controller};
use crate::error::require_positive;
use crate::math::{M3, V3, log_so3, mat_mul, norm, quat_near, sub, transpose};
use crate::robot::{ArmConfig, ArmModel, SceneIds, fr3, scene_xml};
use crate::sensors::{FtConfig, FtSensor, RayCamera, gaussian_blur};
use crate::tasks::{Goal, Status, Task, ToolContact, Workspace, make_task};

/// State vector layout: TCP position (3), TCP orientation quaternion w x y z (4), joints (7).
pub const STATE_DIM: usize = 14;
/// Action layout: dx (3, m), d-alpha (3, rad), gripper (1, unused by the five tasks).
pub const ACTION_DIM: usize = 7;

/// Environment settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EnvConfig {
    /// Square image size (pixels).
    pub image_size: usize,
    /// Render the cameras (off: black images, for fast physics-only runs).
    pub cameras: bool,
    /// Episode time limit (s): the paper's 60 s.
    pub timeout: f64,
    /// Where objects are placed (the paper's 32 x 20 cm by default).
    pub workspace: Workspace,
    /// Controller gains and limits.
    pub control: ControlConfig,
    /// F/T sensor model.
    pub ft: FtConfig,
    /// The arm's joint friction and encoder noise.
    pub arm: ArmConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            cameras: true,
            timeout: 60.0,
            workspace: Workspace::default(),
            control: ControlConfig::default(),
            ft: FtConfig::default(),
            arm: ArmConfig::default(),
        }
    }
}

impl EnvConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(8..=512).contains(&self.image_size) {
            return Err(SimError::Config {
                field: "image_size",
                value: self.image_size.to_string(),
                reason: "must be in 8..=512".into(),
            });
        }
        require_positive(&[("timeout", self.timeout)])?;
        self.workspace.validate()?;
        self.control.validate()?;
        self.arm.validate()?;
        self.ft.validate()
    }
}

/// Ground truth about the episode so far, for logs and failure analysis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    /// Episode time (s).
    pub time: f64,
    /// Policy steps taken.
    pub steps: usize,
    /// Largest sustained contact force on the tool so far (N; the 100 ms low-pass that force
    /// limits are judged on, not single-millisecond contact spikes).
    pub peak_force: f64,
    /// Time of the first tool contact (s).
    pub contact_onset: Option<f64>,
    /// Contact force on the tool now (N).
    pub contact_force: f64,
    /// Task progress in [0, 1].
    pub progress: f64,
}

struct Episode {
    seed: u64,
    task: Box<dyn Task>,
    data: Data,
    ids: SceneIds,
    controller: Controller,
    arm: ArmModel,
    ft: FtSensor,
    obs: Observation,
    contact: ToolContact,
    physics_steps: u64,
    t0: f64,
    policy_steps: usize,
    peak: f64,
    onset: Option<f64>,
    status: Status,
}

/// One task's environment. `reset(seed)` starts an episode; the same seed gives the same
/// episode, bit for bit.
pub struct Env {
    task: TaskId,
    cfg: EnvConfig,
    exterior: RayCamera,
    wrist: RayCamera,
    ep: Option<Episode>,
}

/// The exterior camera: in front of the robot, looking back at the workspace.
const EXTERIOR_EYE: V3 = [1.05, 0.0, 0.55];
const EXTERIOR_AT: V3 = [0.5, 0.0, 0.03];

/// Tool orientation at home: z down, x along world x.
const TOOL_DOWN: M3 = [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0];
/// Its quaternion `[w, x, y, z]`, a half turn about x: the state's quaternion takes the sign
/// nearer this one, so it stays continuous around the tool-down posture (see [`quat_near`]).
const TOOL_DOWN_QUAT: [f64; 4] = [0.0, 1.0, 0.0, 0.0];

impl Env {
    /// An environment for a task; no episode until [`Env::reset`].
    pub fn new(task: TaskId, cfg: EnvConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        let n = cfg.image_size;
        Ok(Self {
            task,
            exterior: RayCamera::new(n, n, 42f64.to_radians()),
            wrist: RayCamera::new(n, n, 70f64.to_radians()),
            cfg,
            ep: None,
        })
    }

    /// The task.
    pub fn task(&self) -> TaskId {
        self.task
    }

    /// The settings.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Starts the episode of `seed`: layout and hidden parameters, home pose (uniform in a 5 cm
    /// cube), settling, sensor tare. Returns the first observation.
    pub fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut task = make_task(self.task, &mut rng, &self.cfg.workspace);
        let home = [
            0.45 + rng.random_range(-0.025..0.025),
            rng.random_range(-0.025..0.025),
            0.17 + rng.random_range(-0.025..0.025),
        ];
        let xml = scene_xml(self.task.name(), &task.tool(), &task.objects_xml());
        let model = Arc::new(Model::from_xml(&xml)?);
        task.bind(&model)?;
        let ids = SceneIds::resolve(&model)?;
        let mut data = Data::new(model.clone())?;
        solve_home(&mut data, &ids, home, &TOOL_DOWN)?;
        let mut controller = Controller::new(self.cfg.control, ids.clone(), model.nv())?;
        controller.hold(&data);
        let noise_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x454e_434f_4445);
        let mut arm = ArmModel::sample(&self.cfg.arm, &mut rng, noise_rng, model.nv());
        arm.settle(&data, &ids);
        // Settle under control for 0.3 s.
        for _ in 0..300 {
            data.step1();
            controller.apply(&mut data);
            arm.apply(&mut data, &ids);
            task.before_step(&mut data);
            data.step2();
        }
        controller.hold(&data);
        let mut ft = FtSensor::new(self.cfg.ft, FT_HZ, seed ^ 0x0046_5453_454e)?;
        ft.tare(true_wrench(&data, &ids), 40);
        let window = ft.window();
        let mut ep = Episode {
            seed,
            task,
            t0: data.time(),
            data,
            ids,
            controller,
            arm,
            ft,
            obs: Observation {
                images: Vec::new(),
                state: Vec::new(),
                wrench: window.clone(),
                history: vec![window; HISTORY_LEN],
                instruction: self.task.instruction().to_string(),
            },
            contact: ToolContact::default(),
            physics_steps: 0,
            policy_steps: 0,
            peak: 0.0,
            onset: None,
            status: Status::Running,
        };
        self.observe(&mut ep);
        let obs = ep.obs.clone();
        self.ep = Some(ep);
        Ok(obs)
    }

    /// One 15 Hz step with `action = [dx, dy, dz, dax, day, daz, (gripper)]` (m, rad; base frame,
    /// the translation relative to the measured pose or the reference, as
    /// `control.action_frame` says). Returns the next observation and the status; the episode
    /// ends on success, failure or the time limit.
    pub fn step(&mut self, action: &[f32]) -> Result<(Observation, Status), SimError> {
        let (dx, da) = parse_action(action)?;
        let mut ep = self.take_running()?;
        let end = ((ep.policy_steps + 1) as f64 * CONTROL_HZ / POLICY_HZ).round() as u64;
        // The policy period in whole control steps (66 or 67 ms): the segment ends exactly when
        // the next command arrives.
        let period = (end - ep.physics_steps) as f64 / CONTROL_HZ;
        ep.controller.command(&ep.data, dx, da, period);
        while ep.physics_steps < end {
            if physics_tick(&mut ep) {
                break;
            }
        }
        if ep.data.diverged() {
            return Err(self.diverged(ep));
        }
        ep.policy_steps += 1;
        ep.status = self.judge(&ep);
        ep.obs.push_window(ep.ft.window());
        self.observe(&mut ep);
        let out = (ep.obs.clone(), ep.status);
        self.ep = Some(ep);
        Ok(out)
    }

    /// Expresses `action`, a command in the measured frame (what the scripted demonstrators and
    /// agents compute), in this environment's action frame (`control.action_frame`), in place:
    /// [`Env::step`] then executes it as the measured-frame command would have been. The
    /// identity in the measured frame.
    pub fn from_measured(&self, action: &mut [f32]) -> Result<(), SimError> {
        let (dx, _) = parse_action(action)?;
        let ep = self
            .ep
            .as_ref()
            .ok_or(SimError::State("action before reset"))?;
        let d = ep.controller.from_measured(&ep.data, dx);
        for (a, v) in action.iter_mut().zip(d) {
            *a = v as f32;
        }
        Ok(())
    }

    /// The 1 kHz interface of a real-time runner, part 1: command a move by `action` (as in
    /// [`Env::step`]) that the controller's trajectory spreads
    /// over `duration` seconds. Physics advances only through [`Env::tick`].
    pub fn command(&mut self, action: &[f32], duration: f64) -> Result<(), SimError> {
        let (dx, da) = parse_action(action)?;
        if !(duration.is_finite() && duration > 0.0) {
            return Err(SimError::Action(format!(
                "the move's duration must be positive, got {duration}"
            )));
        }
        let ep = self.running_mut()?;
        ep.controller.command(&ep.data, dx, da, duration);
        Ok(())
    }

    /// Part 2: stop and hold the measured pose (watchdog, safety stop).
    pub fn hold(&mut self) -> Result<(), SimError> {
        let ep = self.running_mut()?;
        ep.controller.hold(&ep.data);
        Ok(())
    }

    /// Part 3: one control period (1 ms) of controller and physics, the F/T sensor sampled at
    /// its 400 Hz. Returns the episode's status after it (the time limit included).
    pub fn tick(&mut self) -> Result<Status, SimError> {
        let mut ep = self.take_running()?;
        physics_tick(&mut ep);
        if ep.data.diverged() {
            return Err(self.diverged(ep));
        }
        ep.status = self.judge(&ep);
        let st = ep.status;
        self.ep = Some(ep);
        Ok(st)
    }

    /// Part 4: a 15 Hz frame: the sensor's latest window joins the F/T stream and the cameras
    /// render; returns the observation a policy would get now.
    pub fn capture(&mut self) -> Result<Observation, SimError> {
        let mut ep = self
            .ep
            .take()
            .ok_or(SimError::State("capture before reset"))?;
        ep.policy_steps += 1;
        ep.obs.push_window(ep.ft.window());
        self.observe(&mut ep);
        let obs = ep.obs.clone();
        self.ep = Some(ep);
        Ok(obs)
    }

    /// The episode, which must still be running.
    fn take_running(&mut self) -> Result<Episode, SimError> {
        let ep = self.ep.take().ok_or(SimError::State("step before reset"))?;
        if ep.status.done() {
            self.ep = Some(ep);
            return Err(SimError::State("the episode is over; call reset"));
        }
        Ok(ep)
    }

    fn running_mut(&mut self) -> Result<&mut Episode, SimError> {
        match self.ep.as_mut() {
            None => Err(SimError::State("command before reset")),
            Some(ep) if ep.status.done() => Err(SimError::State("the episode is over; call reset")),
            Some(ep) => Ok(ep),
        }
    }

    /// The task's verdict, or the time limit's.
    fn judge(&self, ep: &Episode) -> Status {
        let st = ep.task.status();
        if !st.done() && ep.data.time() - ep.t0 >= self.cfg.timeout - 1e-9 {
            Status::Failed(ep.task.timeout_failure())
        } else {
            st
        }
    }

    fn diverged(&mut self, ep: Episode) -> SimError {
        let (time, seed) = (ep.data.time(), ep.seed);
        self.ep = Some(ep);
        SimError::Unstable { time, seed }
    }

    fn observe(&mut self, ep: &mut Episode) {
        let mut p = ep.data.site_pos(ep.ids.tcp);
        let mut joints = [0.0; 7];
        ep.arm.observe(&ep.data, &ep.ids, &mut p, &mut joints);
        let r = ep.data.site_mat(ep.ids.tcp);
        let q = quat_near(&r, &TOOL_DOWN_QUAT);
        let mut state = Vec::with_capacity(STATE_DIM);
        state.extend(p.iter().map(|&v| v as f32));
        state.extend(q.iter().map(|&v| v as f32));
        state.extend(joints.iter().map(|&a| a as f32));
        ep.obs.state = state;
        let n = self.cfg.image_size;
        ep.obs.images = if self.cfg.cameras {
            let task = &ep.task;
            let shade = |g: usize, pt: V3| task.shade(g, pt);
            let ext_rot = look_at(EXTERIOR_EYE, EXTERIOR_AT);
            let ext = self
                .exterior
                .render(&mut ep.data, EXTERIOR_EYE, &ext_rot, None, &shade)
                .image;
            let cam = ep.ids.wrist_cam;
            let (eye, rot) = (ep.data.site_pos(cam), ep.data.site_mat(cam));
            let wrist = self
                .wrist
                .render(&mut ep.data, eye, &rot, Some(ep.ids.flange_body), &shade)
                .image;
            let sigma = task.blur_sigma();
            vec![gaussian_blur(ext, sigma), gaussian_blur(wrist, sigma)]
        } else {
            vec![Image::black(n, n), Image::black(n, n)]
        };
    }

    /// The current observation.
    pub fn observation(&self) -> Option<&Observation> {
        self.ep.as_ref().map(|e| &e.obs)
    }

    /// The privileged goal of the running episode (for demonstrators).
    pub fn goal(&self) -> Option<&Goal> {
        self.ep.as_ref().map(|e| e.task.goal())
    }

    /// The episode's status.
    pub fn status(&self) -> Option<Status> {
        self.ep.as_ref().map(|e| e.status)
    }

    /// Ground truth about the running episode.
    pub fn info(&self) -> Option<EpisodeInfo> {
        self.ep.as_ref().map(|e| EpisodeInfo {
            time: e.data.time() - e.t0,
            steps: e.policy_steps,
            peak_force: e.peak,
            contact_onset: e.onset,
            contact_force: e.contact.magnitude(),
            progress: e.task.progress(),
        })
    }

    /// Whether the running episode's goal has been reached, only the release left (ground
    /// truth: [`Task::reached`](crate::Task::reached)).
    pub fn reached(&self) -> Option<bool> {
        self.ep.as_ref().map(|e| e.task.reached())
    }

    /// What a labelling demonstrator is told now ([`crate::Demonstrator::told`]): whether the
    /// tool works the object and whether the goal has been reached (ground truth).
    pub fn truth(&self) -> Option<crate::Truth> {
        self.ep.as_ref().map(|e| crate::Truth {
            engaged: e.task.engaged(),
            reached: e.task.reached(),
        })
    }

    /// The true (noise-free, untared) wrench at the sensor now.
    pub fn true_wrench(&self) -> Option<[f64; 6]> {
        self.ep.as_ref().map(|e| true_wrench(&e.data, &e.ids))
    }

    /// The tool centre point now (m) and the controller's reference position.
    pub fn tcp_and_reference(&self) -> Option<(V3, V3)> {
        self.ep.as_ref().map(|e| {
            (
                e.data.site_pos(e.ids.tcp),
                e.controller.reference(e.data.time()).p,
            )
        })
    }

    /// The sensor's current window (after the tare).
    pub fn window(&self) -> Option<ForceWindow> {
        self.ep.as_ref().map(|e| e.ft.window())
    }

    /// The sensor's newest 400 Hz sample (after the tare): what a safety monitor reads.
    pub fn latest_wrench(&self) -> Option<[f32; 6]> {
        self.ep.as_ref().map(|e| e.ft.latest())
    }

    /// The F/T sensor frame now (row-major rotation, columns are its axes in world).
    pub fn sensor_frame(&self) -> Option<M3> {
        self.ep.as_ref().map(|e| e.data.site_mat(e.ids.ft))
    }

    /// Mass of the tool (kg).
    pub fn tool_mass(&self) -> Option<f64> {
        self.ep
            .as_ref()
            .map(|e| e.data.model().subtree_mass(e.ids.tool_body))
    }

    /// Runs the physics and controller for `seconds` without a new command (tests, benchmarks).
    pub fn idle(&mut self, seconds: f64) -> Result<(), SimError> {
        let ep = self
            .ep
            .as_mut()
            .ok_or(SimError::State("idle before reset"))?;
        let n = (seconds * CONTROL_HZ).round() as usize;
        for _ in 0..n {
            ep.data.step1();
            ep.controller.apply(&mut ep.data);
            ep.arm.apply(&mut ep.data, &ep.ids);
            ep.task.before_step(&mut ep.data);
            ep.data.step2();
        }
        Ok(())
    }
}

/// `[dx, dy, dz, dax, day, daz, ..]` as vectors, refusing short or non-finite actions.
fn parse_action(action: &[f32]) -> Result<(V3, V3), SimError> {
    if action.len() < 6 {
        return Err(SimError::Action(format!(
            "expected at least 6 values (dx, d-alpha), got {}",
            action.len()
        )));
    }
    if let Some(i) = action.iter().position(|v| !v.is_finite()) {
        return Err(SimError::Action(format!("value {i} is {}", action[i])));
    }
    let v = |i: usize| action[i] as f64;
    Ok(([v(0), v(1), v(2)], [v(3), v(4), v(5)]))
}

/// One control period: controller, physics, contact bookkeeping, the task's judgement and the
/// F/T sensor at 400 Hz. Returns whether the task has finished.
fn physics_tick(ep: &mut Episode) -> bool {
    let dt = 1.0 / CONTROL_HZ;
    ep.data.step1();
    ep.controller.apply(&mut ep.data);
    ep.arm.apply(&mut ep.data, &ep.ids);
    ep.task.before_step(&mut ep.data);
    ep.data.step2();
    ep.physics_steps += 1;
    tool_contact(&ep.data, &ep.ids, &mut ep.contact);
    let f = ep.contact.magnitude();
    let t = ep.data.time() - ep.t0;
    if f > 0.0 && ep.onset.is_none() {
        ep.onset = Some(t);
    }
    ep.peak = ep.peak.max(ep.contact.sustained);
    let tcp = ep.data.site_pos(ep.ids.tcp);
    ep.task.after_step(&ep.data, &ep.contact, tcp, dt);
    let k = ep.physics_steps;
    if (k * FT_HZ as u64) / CONTROL_HZ as u64 != ((k - 1) * FT_HZ as u64) / CONTROL_HZ as u64 {
        let w = true_wrench(&ep.data, &ep.ids);
        ep.ft.sample(w);
    }
    ep.task.status().done()
}

/// MuJoCo's force and torque sensors at the tool's site report the wrench the flange side (the
/// sensor) exerts on the tool, which is this crate's convention as it stands (the weight test
/// checks it: at rest the reading holds the tool up).
fn true_wrench(data: &Data, ids: &SceneIds) -> [f64; 6] {
    let s = data.sensordata();
    let (f, t) = (ids.force.adr, ids.torque.adr);
    [s[f], s[f + 1], s[f + 2], s[t], s[t + 1], s[t + 2]]
}

fn tool_contact(data: &Data, ids: &SceneIds, out: &mut ToolContact) {
    let dt = data.model().timestep();
    out.force = [0.0; 3];
    out.geoms.clear();
    for (i, c) in data.contacts().enumerate() {
        let (t1, t2) = (ids.is_tool_geom(c.geom1), ids.is_tool_geom(c.geom2));
        if t1 == t2 {
            continue;
        }
        // mj_contactForce gives the force geom1 exerts on geom2 along the contact frame.
        let f = data.contact_force_world(i);
        let s = if t2 { 1.0 } else { -1.0 };
        for k in 0..3 {
            out.force[k] += s * f[k];
        }
        let other = if t1 { c.geom2 } else { c.geom1 };
        if !out.geoms.contains(&other) {
            out.geoms.push(other);
        }
    }
    let a = dt / (SUSTAIN_TAU + dt);
    out.sustained += a * (out.magnitude() - out.sustained);
}

/// Time constant of the sustained-force low-pass (s). 100 ms: a part breaks under a push that
/// lasts, not under the few-millisecond spike of the stiff contact model when the tool taps a
/// surface at a few cm/s (with 20 ms, a policy's 9 cm/s touch-down on the plug's plate read as a
/// 40 N push and "broke" the socket at first contact: a misalignment mislabelled as a force
/// failure).
const SUSTAIN_TAU: f64 = 0.1;

/// A camera rotation (columns x right, y down, z forward) looking from `eye` at `at`, world z up.
fn look_at(eye: V3, at: V3) -> M3 {
    let f = sub(at, eye);
    let f = crate::math::scale(f, 1.0 / norm(f));
    let right = crate::math::cross(f, [0.0, 0.0, 1.0]);
    let right = crate::math::scale(right, 1.0 / norm(right));
    let down = crate::math::cross(f, right);
    [
        right[0], down[0], f[0], right[1], down[1], f[1], right[2], down[2], f[2],
    ]
}

/// Damped least-squares inverse kinematics from the ready posture to a TCP pose.
fn solve_home(data: &mut Data, ids: &SceneIds, p: V3, r: &M3) -> Result<(), SimError> {
    let nv = data.model().nv();
    let mut q = fr3::Q_READY;
    let mut jp = vec![0.0; 3 * nv];
    let mut jr = vec![0.0; 3 * nv];
    for _ in 0..200 {
        for k in 0..7 {
            data.qpos_mut()[ids.arm_qpos[k]] = q[k];
        }
        data.forward();
        let ep = sub(data.site_pos(ids.tcp), p);
        let er = log_so3(&mat_mul(&data.site_mat(ids.tcp), &transpose(r)));
        let e = [ep[0], ep[1], ep[2], er[0], er[1], er[2]];
        if e.iter().map(|v| v * v).sum::<f64>().sqrt() < 1e-9 {
            data.qvel_mut().iter_mut().for_each(|v| *v = 0.0);
            data.forward();
            return Ok(());
        }
        data.jac_site(ids.tcp, &mut jp, &mut jr)?;
        let col = |row: usize, k: usize| {
            if row < 3 {
                jp[row * nv + ids.arm_dof[k]]
            } else {
                jr[(row - 3) * nv + ids.arm_dof[k]]
            }
        };
        // dq = J^T (J J^T + mu I)^-1 e
        let mut a = [[0.0f64; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = (0..7).map(|k| col(i, k) * col(j, k)).sum();
            }
        }
        let mut y = e;
        if !crate::math::cholesky_solve(&mut a, &mut y, 1e-6) {
            break;
        }
        for k in 0..7 {
            let dq: f64 = (0..6).map(|i| col(i, k) * y[i]).sum();
            let (lo, hi) = fr3::Q_LIMITS[k];
            q[k] = (q[k] - dq).clamp(lo + 0.01, hi - 0.01);
        }
    }
    Err(SimError::Ik(p))
}
