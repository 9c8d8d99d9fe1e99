//! The robot and the scene around it: the FR3 from parameters, the tool on the wrist F/T
//! sensor, the table, the cameras, and the task's objects, assembled into one MJCF document.

mod arm_model;
pub mod fr3;
mod scene;

pub use arm_model::{ArmConfig, ArmModel, PANDA_COULOMB};

pub use scene::{SceneIds, Tool, scene_xml};
