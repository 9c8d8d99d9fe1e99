use std::ffi::{CStr, CString, c_char};
use std::ptr::NonNull;

use crate::{HEADER_VERSION, MjError, sys};

/// Kinds of named objects looked up by [`Model::id`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjKind {
    /// A body.
    Body,
    /// A joint.
    Joint,
    /// A geom.
    Geom,
    /// A site.
    Site,
    /// An actuator.
    Actuator,
    /// A sensor.
    Sensor,
}

impl ObjKind {
    fn raw(self) -> i32 {
        (match self {
            ObjKind::Body => sys::mjtObj_mjOBJ_BODY,
            ObjKind::Joint => sys::mjtObj_mjOBJ_JOINT,
            ObjKind::Geom => sys::mjtObj_mjOBJ_GEOM,
            ObjKind::Site => sys::mjtObj_mjOBJ_SITE,
            ObjKind::Actuator => sys::mjtObj_mjOBJ_ACTUATOR,
            ObjKind::Sensor => sys::mjtObj_mjOBJ_SENSOR,
        }) as i32
    }

    fn name(self) -> &'static str {
        match self {
            ObjKind::Body => "body",
            ObjKind::Joint => "joint",
            ObjKind::Geom => "geom",
            ObjKind::Site => "site",
            ObjKind::Actuator => "actuator",
            ObjKind::Sensor => "sensor",
        }
    }
}

/// Where a sensor's values live in `sensordata`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SensorSlot {
    /// First index into `sensordata`.
    pub adr: usize,
    /// Number of values.
    pub dim: usize,
}

/// A compiled MuJoCo model (`mjModel`). Read-only once built, so it is shared across threads.
pub struct Model {
    ptr: NonNull<sys::mjModel>,
}

// SAFETY: an mjModel is plain memory owned by this value; MuJoCo only reads it during simulation,
// and the wrapper gives out no interior mutability.
unsafe impl Send for Model {}
// SAFETY: as above; concurrent reads of an mjModel are what MuJoCo's own multi-threaded rollouts do.
unsafe impl Sync for Model {}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: the pointer came from mj_compile and is freed once.
        unsafe { sys::mj_deleteModel(self.ptr.as_ptr()) }
    }
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("nq", &self.nq())
            .field("nv", &self.nv())
            .field("nu", &self.nu())
            .field("nbody", &self.nbody())
            .field("ngeom", &self.ngeom())
            .finish()
    }
}

impl Model {
    /// Parses and compiles an MJCF document. MuJoCo's parse or compile message is returned as
    /// [`MjError::Load`]; a library of another version than the bindings is refused.
    pub fn from_xml(xml: &str) -> Result<Self, MjError> {
        // SAFETY: mj_version takes no arguments.
        let linked = unsafe { sys::mj_version() };
        if linked != HEADER_VERSION {
            return Err(MjError::Version {
                linked,
                expected: HEADER_VERSION,
            });
        }
        let text = CString::new(xml)
            .map_err(|_| MjError::Load("the XML text contains a NUL byte".into()))?;
        let mut err = [0 as c_char; 1024];
        // SAFETY: text is NUL-terminated; err is a writable buffer of the size passed.
        let spec = unsafe {
            sys::mj_parseXMLString(
                text.as_ptr(),
                std::ptr::null(),
                err.as_mut_ptr(),
                err.len() as i32,
            )
        };
        if spec.is_null() {
            return Err(MjError::Load(c_text(&err, "parse error")));
        }
        // SAFETY: spec is a valid spec returned above; it is deleted exactly once below.
        let model = unsafe { sys::mj_compile(spec, std::ptr::null()) };
        let result = match NonNull::new(model) {
            Some(ptr) => Ok(Model { ptr }),
            None => {
                // SAFETY: mjs_getError returns a NUL-terminated string owned by the spec.
                let msg = unsafe { CStr::from_ptr(sys::mjs_getError(spec)) }
                    .to_string_lossy()
                    .into_owned();
                Err(MjError::Load(if msg.is_empty() {
                    "compile error".into()
                } else {
                    msg
                }))
            }
        };
        // SAFETY: spec is valid and no longer used (the model is a separate allocation).
        unsafe { sys::mj_deleteSpec(spec) };
        result
    }

    pub(crate) fn raw(&self) -> &sys::mjModel {
        // SAFETY: the pointer is valid for the lifetime of self.
        unsafe { self.ptr.as_ref() }
    }

    pub(crate) fn as_ptr(&self) -> *const sys::mjModel {
        self.ptr.as_ptr()
    }

    /// Generalised coordinates.
    pub fn nq(&self) -> usize {
        self.raw().nq as usize
    }
    /// Degrees of freedom.
    pub fn nv(&self) -> usize {
        self.raw().nv as usize
    }
    /// Actuators.
    pub fn nu(&self) -> usize {
        self.raw().nu as usize
    }
    /// Bodies, the world included.
    pub fn nbody(&self) -> usize {
        self.raw().nbody as usize
    }
    /// Geoms.
    pub fn ngeom(&self) -> usize {
        self.raw().ngeom as usize
    }
    /// Sites.
    pub fn nsite(&self) -> usize {
        self.raw().nsite as usize
    }
    /// Physics time step (s).
    pub fn timestep(&self) -> f64 {
        self.raw().opt.timestep
    }

    /// The id of a named object.
    pub fn id(&self, kind: ObjKind, name: &str) -> Result<usize, MjError> {
        let missing = || MjError::NoSuchName {
            kind: kind.name(),
            name: name.to_string(),
        };
        let c = CString::new(name).map_err(|_| missing())?;
        // SAFETY: the model is valid and c is NUL-terminated.
        let id = unsafe { sys::mj_name2id(self.as_ptr(), kind.raw(), c.as_ptr()) };
        if id < 0 {
            Err(missing())
        } else {
            Ok(id as usize)
        }
    }

    /// The name of an object, if it has one.
    pub fn name(&self, kind: ObjKind, id: usize) -> Option<String> {
        // SAFETY: mj_id2name returns null or a NUL-terminated string inside the model.
        let p = unsafe { sys::mj_id2name(self.as_ptr(), kind.raw(), id as i32) };
        (!p.is_null()).then(|| unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
    }

    /// Where a named sensor writes into `sensordata`.
    pub fn sensor(&self, name: &str) -> Result<SensorSlot, MjError> {
        let id = self.id(ObjKind::Sensor, name)?;
        let m = self.raw();
        // SAFETY: id < nsensor, so both arrays hold an entry for it.
        let (adr, dim) = unsafe { (*m.sensor_adr.add(id), *m.sensor_dim.add(id)) };
        Ok(SensorSlot {
            adr: adr as usize,
            dim: dim as usize,
        })
    }

    /// A geom's colour, RGBA in [0, 1].
    pub fn geom_rgba(&self, geom: usize) -> [f32; 4] {
        assert!(geom < self.ngeom(), "geom {geom} out of range");
        // SAFETY: geom_rgba has 4 floats per geom and geom < ngeom.
        let p = unsafe { self.raw().geom_rgba.add(4 * geom) };
        unsafe { [*p, *p.add(1), *p.add(2), *p.add(3)] }
    }

    /// The body a geom belongs to.
    pub fn geom_body(&self, geom: usize) -> usize {
        assert!(geom < self.ngeom(), "geom {geom} out of range");
        // SAFETY: geom < ngeom.
        unsafe { *self.raw().geom_bodyid.add(geom) as usize }
    }

    /// The geoms of a body, as a half-open id range (MuJoCo stores them contiguously).
    pub fn body_geoms(&self, body: usize) -> std::ops::Range<usize> {
        assert!(body < self.nbody(), "body {body} out of range");
        // SAFETY: body < nbody; both arrays have one entry per body.
        let (adr, num) = unsafe {
            (
                *self.raw().body_geomadr.add(body),
                *self.raw().body_geomnum.add(body),
            )
        };
        if num <= 0 {
            0..0
        } else {
            adr as usize..(adr + num) as usize
        }
    }

    /// Mass of a body and everything attached below it (kg).
    pub fn subtree_mass(&self, body: usize) -> f64 {
        assert!(body < self.nbody(), "body {body} out of range");
        // SAFETY: body < nbody.
        unsafe { *self.raw().body_subtreemass.add(body) }
    }

    /// The qpos address of a joint.
    pub fn joint_qpos_adr(&self, joint: usize) -> usize {
        // SAFETY: joint index checked against njnt.
        assert!(
            joint < self.raw().njnt as usize,
            "joint {joint} out of range"
        );
        unsafe { *self.raw().jnt_qposadr.add(joint) as usize }
    }

    /// The dof address of a joint.
    pub fn joint_dof_adr(&self, joint: usize) -> usize {
        assert!(
            joint < self.raw().njnt as usize,
            "joint {joint} out of range"
        );
        // SAFETY: joint < njnt.
        unsafe { *self.raw().jnt_dofadr.add(joint) as usize }
    }
}

fn c_text(buf: &[c_char], fallback: &str) -> String {
    let bytes: Vec<u8> = buf
        .iter()
        .take_while(|&&c| c != 0)
        .map(|&c| c as u8)
        .collect();
    let s = String::from_utf8_lossy(&bytes).trim().to_string();
    if s.is_empty() {
        fallback.to_string()
    } else {
        s
    }
}
