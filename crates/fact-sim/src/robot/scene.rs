use std::fmt::Write as _;

use fact_mujoco::{Model, ObjKind, SensorSlot};

use super::fr3;
use crate::SimError;

/// Height of the wrist F/T sensor between flange and tool (m): a SensONE-sized disc.
pub const SENSOR_HEIGHT: f64 = 0.022;

/// A tool held rigidly below the F/T sensor. Its frame has z pointing from the sensor towards
/// the tip (down when the arm points down) and x along world x at the ready posture.
#[derive(Debug, Clone)]
pub struct Tool {
    /// MJCF geoms in the tool frame (class `tool`, masses given per geom).
    pub geoms: String,
    /// Distance from the sensor face to the tool centre point at the tip (m).
    pub tip: f64,
}

/// Collision classes (contype/conaffinity; two geoms touch when either's contype shares a bit
/// with the other's conaffinity): fixtures and the table 9/1, moving task parts 2/2, the tool
/// 3/3, the arm's links 4/8. The tool touches everything; the arm touches the table and the
/// fixtures (a policy cannot drive the wrist through them) but neither itself, the tool, nor the
/// moving parts; fixtures and moving parts never touch each other.
const DEFAULTS: &str = r#"<default>
  <joint armature="0.1" damping="0.5"/>
  <geom solref="0.01 1" friction="0.4 0.005 0.0001"/>
  <default class="fr3_link"><geom contype="4" conaffinity="8" rgba="0.9 0.9 0.92 1"/></default>
  <default class="tool"><geom contype="3" conaffinity="3" rgba="0.15 0.15 0.15 1"/></default>
  <default class="fixture"><geom contype="9" conaffinity="1" rgba="0.85 0.85 0.8 1"/></default>
  <default class="moving"><geom contype="2" conaffinity="2" rgba="0.8 0.2 0.2 1"/></default>
  <default class="visual"><geom contype="0" conaffinity="0"/></default>
</default>"#;

/// The whole scene: FR3 on a table (top at z = 0), the tool on the wrist sensor, the wrist
/// camera mount, and `objects` (MJCF worldbody content of the task).
pub fn scene_xml(name: &str, tool: &Tool, objects: &str) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        "<mujoco model=\"fact-{name}\"><compiler angle=\"radian\" autolimits=\"true\"/>\
         <option timestep=\"0.001\" integrator=\"implicitfast\"/>\
         <size memory=\"4M\"/>{DEFAULTS}<worldbody>\
         <geom name=\"table\" class=\"fixture\" type=\"box\" pos=\"0.45 0 -0.02\" size=\"0.65 0.6 0.02\" rgba=\"0.62 0.52 0.4 1\"/>"
    );
    let h = SENSOR_HEIGHT;
    // The wrist camera: on the flange, 7 cm to the side, looking down the tool at a point 2 cm
    // past the tip. Site frame = camera frame: x right, y down, z forward.
    let cam_off = [0.0, 0.07, 0.02];
    let look_z = h + tool.tip + 0.02;
    let tilt = (cam_off[1] / (look_z - cam_off[2])).atan();
    // Rotate about x by +tilt so the camera's z (forward) leans from +z towards -y.
    let (sh, ch) = (tilt * 0.5).sin_cos();
    let flange = format!(
        "<geom class=\"visual\" type=\"cylinder\" size=\"0.0225 {}\" pos=\"0 0 {}\" rgba=\"0.2 0.3 0.7 1\"/>\
         <site name=\"wrist_cam\" pos=\"{} {} {}\" quat=\"{ch} {sh} 0 0\"/>\
         <geom class=\"visual\" type=\"box\" size=\"0.012 0.02 0.012\" pos=\"0 0.065 0.01\" rgba=\"0.1 0.1 0.1 1\"/>\
         <body name=\"tool\" pos=\"0 0 {h}\"><site name=\"ft\"/>{}<site name=\"tcp\" pos=\"0 0 {}\"/></body>",
        h * 0.5,
        h * 0.5,
        cam_off[0],
        cam_off[1],
        cam_off[2],
        tool.geoms,
        tool.tip
    );
    s.push_str(&fr3::arm_xml(&flange));
    s.push_str(objects);
    s.push_str("</worldbody>");
    s.push_str(&fr3::actuators_xml());
    s.push_str("<sensor><force name=\"ft_force\" site=\"ft\"/><torque name=\"ft_torque\" site=\"ft\"/></sensor></mujoco>");
    s
}

/// Indices the simulation needs, resolved once per compiled model.
#[derive(Debug, Clone)]
pub struct SceneIds {
    /// Tool centre point site.
    pub tcp: usize,
    /// F/T sensor site.
    pub ft: usize,
    /// Wrist camera site.
    pub wrist_cam: usize,
    /// The tool body.
    pub tool_body: usize,
    /// The flange body.
    pub flange_body: usize,
    /// Force sensor slot.
    pub force: SensorSlot,
    /// Torque sensor slot.
    pub torque: SensorSlot,
    /// qpos addresses of the seven arm joints.
    pub arm_qpos: [usize; 7],
    /// dof addresses of the seven arm joints.
    pub arm_dof: [usize; 7],
    /// The tool's geoms.
    pub tool_geoms: std::ops::Range<usize>,
}

impl SceneIds {
    /// Looks everything up; a missing name is an error naming it.
    pub fn resolve(model: &Model) -> Result<Self, SimError> {
        let mut arm_qpos = [0; 7];
        let mut arm_dof = [0; 7];
        for (i, j) in fr3::JOINTS.iter().enumerate() {
            let id = model.id(ObjKind::Joint, j)?;
            arm_qpos[i] = model.joint_qpos_adr(id);
            arm_dof[i] = model.joint_dof_adr(id);
        }
        let tool_body = model.id(ObjKind::Body, "tool")?;
        let tool_geoms = model.body_geoms(tool_body);
        if tool_geoms.is_empty() {
            return Err(SimError::Scene("the tool has no geoms".into()));
        }
        Ok(Self {
            tcp: model.id(ObjKind::Site, "tcp")?,
            ft: model.id(ObjKind::Site, "ft")?,
            wrist_cam: model.id(ObjKind::Site, "wrist_cam")?,
            tool_body,
            flange_body: model.id(ObjKind::Body, "flange")?,
            force: model.sensor("ft_force")?,
            torque: model.sensor("ft_torque")?,
            arm_qpos,
            arm_dof,
            tool_geoms,
        })
    }

    /// Whether a geom belongs to the tool.
    pub fn is_tool_geom(&self, g: usize) -> bool {
        self.tool_geoms.contains(&g)
    }
}
