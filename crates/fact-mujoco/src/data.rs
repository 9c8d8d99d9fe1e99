use std::ptr::NonNull;
use std::sync::Arc;

use crate::{MjError, Model, sys};

/// One active contact, as the wrapper reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// First geom.
    pub geom1: usize,
    /// Second geom.
    pub geom2: usize,
    /// Contact point (world, m).
    pub pos: [f64; 3],
    /// Penetration distance (m; negative when penetrating).
    pub dist: f64,
}

/// Simulation state (`mjData`) of a [`Model`].
pub struct Data {
    ptr: NonNull<sys::mjData>,
    model: Arc<Model>,
}

// SAFETY: mjData is plain memory owned by this value; every mutation goes through &mut self.
unsafe impl Send for Data {}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: the pointer came from mj_makeData and is freed once.
        unsafe { sys::mj_deleteData(self.ptr.as_ptr()) }
    }
}

macro_rules! slices {
    ($( $(#[$doc:meta])* $name:ident, $name_mut:ident, $field:ident, $len:expr; )*) => {
        $(
            $(#[$doc])*
            pub fn $name(&self) -> &[f64] {
                let n = $len(self.model.raw());
                // SAFETY: MuJoCo allocates this array with n values for the data's model.
                unsafe { std::slice::from_raw_parts(self.raw().$field, n) }
            }
            $(#[$doc])*
            pub fn $name_mut(&mut self) -> &mut [f64] {
                let n = $len(self.model.raw());
                // SAFETY: as above, and &mut self makes the borrow unique.
                unsafe { std::slice::from_raw_parts_mut(self.raw_mut().$field, n) }
            }
        )*
    };
}

impl Data {
    /// Fresh data for a model, at its reference configuration.
    pub fn new(model: Arc<Model>) -> Result<Self, MjError> {
        // SAFETY: the model is valid.
        let p = unsafe { sys::mj_makeData(model.as_ptr()) };
        let ptr = NonNull::new(p).ok_or(MjError::Alloc)?;
        Ok(Self { ptr, model })
    }

    /// The model this data belongs to.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    fn raw(&self) -> &sys::mjData {
        // SAFETY: valid for the lifetime of self.
        unsafe { self.ptr.as_ref() }
    }

    fn raw_mut(&mut self) -> &mut sys::mjData {
        // SAFETY: valid and uniquely borrowed.
        unsafe { self.ptr.as_mut() }
    }

    fn m(&self) -> *const sys::mjModel {
        self.model.as_ptr()
    }

    /// Back to the reference configuration, zero velocity, time 0.
    pub fn reset(&mut self) {
        // SAFETY: model and data belong together.
        unsafe { sys::mj_resetData(self.m(), self.ptr.as_ptr()) }
    }

    /// One full physics step (`mj_step`).
    pub fn step(&mut self) {
        // SAFETY: model and data belong together.
        unsafe { sys::mj_step(self.m(), self.ptr.as_ptr()) }
    }

    /// First half of a step: positions and velocities are processed (kinematics, mass matrix
    /// and its factorisation, bias forces), so a controller can read them and set controls.
    pub fn step1(&mut self) {
        // SAFETY: model and data belong together.
        unsafe { sys::mj_step1(self.m(), self.ptr.as_ptr()) }
    }

    /// Second half of a step: forces, constraint solving, sensors, integration.
    pub fn step2(&mut self) {
        // SAFETY: model and data belong together.
        unsafe { sys::mj_step2(self.m(), self.ptr.as_ptr()) }
    }

    /// Forward dynamics without integrating (`mj_forward`).
    pub fn forward(&mut self) {
        // SAFETY: model and data belong together.
        unsafe { sys::mj_forward(self.m(), self.ptr.as_ptr()) }
    }

    /// Simulation time (s).
    pub fn time(&self) -> f64 {
        self.raw().time
    }

    /// Whether MuJoCo flagged a bad number in qpos, qvel or qacc since the last reset (an
    /// unstable simulation; MuJoCo resets such data itself).
    pub fn diverged(&self) -> bool {
        let w = &self.raw().warning;
        [
            sys::mjtWarning_mjWARN_BADQPOS,
            sys::mjtWarning_mjWARN_BADQVEL,
            sys::mjtWarning_mjWARN_BADQACC,
        ]
        .iter()
        .any(|&i| w[i as usize].number > 0)
    }

    slices! {
        /// Generalised positions, `nq`.
        qpos, qpos_mut, qpos, |m: &sys::mjModel| m.nq as usize;
        /// Generalised velocities, `nv`.
        qvel, qvel_mut, qvel, |m: &sys::mjModel| m.nv as usize;
        /// Actuator controls, `nu`.
        ctrl, ctrl_mut, ctrl, |m: &sys::mjModel| m.nu as usize;
        /// Generalised forces applied by the user, `nv`.
        qfrc_applied, qfrc_applied_mut, qfrc_applied, |m: &sys::mjModel| m.nv as usize;
        /// Cartesian wrenches applied to bodies by the user, `(nbody, 6)`: force then torque, world frame, at the body's centre of mass.
        xfrc_applied, xfrc_applied_mut, xfrc_applied, |m: &sys::mjModel| 6 * m.nbody as usize;
        /// Coriolis, centrifugal and gravity forces `c(q, qdot)`, `nv` (after `step1`/`forward`).
        qfrc_bias, qfrc_bias_mut, qfrc_bias, |m: &sys::mjModel| m.nv as usize;
        /// Sensor outputs, `nsensordata`.
        sensordata, sensordata_mut, sensordata, |m: &sys::mjModel| m.nsensordata as usize;
        /// Joint accelerations, `nv`.
        qacc, qacc_mut, qacc, |m: &sys::mjModel| m.nv as usize;
        /// Actuator forces, `nu`.
        actuator_force, actuator_force_mut, actuator_force, |m: &sys::mjModel| m.nu as usize;
    }

    fn vec3(&self, p: *const f64, i: usize, n: usize) -> [f64; 3] {
        assert!(i < n, "index {i} out of range ({n})");
        // SAFETY: p points to an (n, 3) array and i < n.
        unsafe { [*p.add(3 * i), *p.add(3 * i + 1), *p.add(3 * i + 2)] }
    }

    fn mat9(&self, p: *const f64, i: usize, n: usize) -> [f64; 9] {
        assert!(i < n, "index {i} out of range ({n})");
        let mut out = [0.0; 9];
        for (k, v) in out.iter_mut().enumerate() {
            // SAFETY: p points to an (n, 9) array and i < n.
            *v = unsafe { *p.add(9 * i + k) };
        }
        out
    }

    /// A site's world position (m).
    pub fn site_pos(&self, site: usize) -> [f64; 3] {
        self.vec3(self.raw().site_xpos, site, self.model.nsite())
    }

    /// A site's world orientation, row-major 3x3 rotation (columns are the site's axes).
    pub fn site_mat(&self, site: usize) -> [f64; 9] {
        self.mat9(self.raw().site_xmat, site, self.model.nsite())
    }

    /// A body's world position (m).
    pub fn body_pos(&self, body: usize) -> [f64; 3] {
        self.vec3(self.raw().xpos, body, self.model.nbody())
    }

    /// A body's world orientation, row-major 3x3.
    pub fn body_mat(&self, body: usize) -> [f64; 9] {
        self.mat9(self.raw().xmat, body, self.model.nbody())
    }

    /// A geom's world position (m).
    pub fn geom_pos(&self, geom: usize) -> [f64; 3] {
        self.vec3(self.raw().geom_xpos, geom, self.model.ngeom())
    }

    /// Translational and rotational Jacobians of a site, each row-major `(3, nv)`.
    pub fn jac_site(&self, site: usize, jacp: &mut [f64], jacr: &mut [f64]) -> Result<(), MjError> {
        let n = 3 * self.model.nv();
        check_len("jacp", n, jacp.len())?;
        check_len("jacr", n, jacr.len())?;
        assert!(site < self.model.nsite(), "site {site} out of range");
        // SAFETY: both buffers hold 3 * nv values; site < nsite.
        unsafe {
            sys::mj_jacSite(
                self.m(),
                self.raw(),
                jacp.as_mut_ptr(),
                jacr.as_mut_ptr(),
                site as i32,
            )
        };
        Ok(())
    }

    /// The dense joint-space inertia matrix `M(q)`, row-major `(nv, nv)` (after `step1`/`forward`).
    pub fn full_m(&self, out: &mut [f64]) -> Result<(), MjError> {
        let nv = self.model.nv();
        check_len("full M", nv * nv, out.len())?;
        // SAFETY: out holds nv * nv values; qM is current after step1/forward.
        unsafe { sys::mj_fullM(self.m(), self.raw(), out.as_mut_ptr()) };
        Ok(())
    }

    /// Solves `M x = y` for `n` right-hand sides, each of length `nv` (row-major `(n, nv)`),
    /// with MuJoCo's factorisation of `M` (after `step1`/`forward`).
    pub fn solve_m(&mut self, x: &mut [f64], y: &[f64], n: usize) -> Result<(), MjError> {
        let len = n * self.model.nv();
        check_len("solve_m x", len, x.len())?;
        check_len("solve_m y", len, y.len())?;
        // SAFETY: both buffers hold n * nv values.
        unsafe {
            sys::mj_solveM(
                self.m(),
                self.ptr.as_ptr(),
                x.as_mut_ptr(),
                y.as_ptr(),
                n as i32,
            )
        };
        Ok(())
    }

    /// The active contacts.
    pub fn contacts(&self) -> impl Iterator<Item = Contact> + '_ {
        let n = self.raw().ncon.max(0) as usize;
        (0..n).map(move |i| {
            // SAFETY: contact holds ncon entries.
            let c = unsafe { &*self.raw().contact.add(i) };
            Contact {
                geom1: c.geom[0] as usize,
                geom2: c.geom[1] as usize,
                pos: c.pos,
                dist: c.dist,
            }
        })
    }

    /// Number of active contacts.
    pub fn ncon(&self) -> usize {
        self.raw().ncon.max(0) as usize
    }

    /// The force of contact `i` in world coordinates (N), acting on geom2 from geom1 (after
    /// `step2`/`forward`).
    pub fn contact_force_world(&self, i: usize) -> [f64; 3] {
        assert!(i < self.ncon(), "contact {i} out of range");
        let mut local = [0.0f64; 6];
        // SAFETY: i < ncon; result holds 6 values.
        unsafe { sys::mj_contactForce(self.m(), self.raw(), i as i32, local.as_mut_ptr()) };
        // SAFETY: contact holds ncon entries.
        let frame = unsafe { (*self.raw().contact.add(i)).frame };
        // f_world = frame^T f_local (rows of frame are the contact axes).
        let mut f = [0.0; 3];
        for (k, fk) in f.iter_mut().enumerate() {
            *fk = (0..3).map(|r| frame[3 * r + k] * local[r]).sum();
        }
        f
    }

    /// Casts `dirs.len() / 3` rays from `origin` (world frame; directions need not be unit, the
    /// distance is in multiples of their length) against visible geoms, skipping the geoms of
    /// `exclude_body` and everything farther than `cutoff`. Writes per ray the hit geom (-1 for
    /// none), the distance (-1 for none) and, if given, the surface normal `(n, 3)`.
    #[allow(clippy::too_many_arguments)]
    pub fn multi_ray(
        &mut self,
        origin: [f64; 3],
        dirs: &[f64],
        exclude_body: Option<usize>,
        cutoff: f64,
        geom: &mut [i32],
        dist: &mut [f64],
        normal: Option<&mut [f64]>,
    ) -> Result<(), MjError> {
        let n = dirs.len() / 3;
        check_len("ray directions", 3 * n, dirs.len())?;
        check_len("ray geoms", n, geom.len())?;
        check_len("ray distances", n, dist.len())?;
        let normal_ptr = match normal {
            Some(buf) => {
                check_len("ray normals", 3 * n, buf.len())?;
                buf.as_mut_ptr()
            }
            None => std::ptr::null_mut(),
        };
        let exclude = exclude_body.map_or(-1, |b| b as i32);
        // SAFETY: every buffer holds n entries of its width; origin has 3 values.
        unsafe {
            sys::mj_multiRay(
                self.m(),
                self.ptr.as_ptr(),
                origin.as_ptr(),
                dirs.as_ptr(),
                std::ptr::null(),
                true,
                exclude,
                geom.as_mut_ptr(),
                dist.as_mut_ptr(),
                normal_ptr,
                n as i32,
                cutoff,
            )
        };
        Ok(())
    }
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), MjError> {
    if expected == got {
        Ok(())
    } else {
        Err(MjError::Length {
            what,
            expected,
            got,
        })
    }
}
