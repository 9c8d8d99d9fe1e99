//! The Franka Research 3 arm, generated as MJCF from its published parameters (Franka's
//! `franka_description`, `robots/fr3`, https://github.com/frankaemika/franka_description): modified DH kinematics, joint position, velocity and torque
//! limits, and link inertials. Link collision shapes are simple capsules between the joints; they
//! collide with the table and the task fixtures, not with each other.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
use std::fmt::Write as _;

/// Modified DH `a_{i-1}` (m) for joints 1..7.
pub const DH_A: [f64; 7] = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088];
/// Modified DH `d_i` (m) for joints 1..7.
pub const DH_D: [f64; 7] = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0];
/// Modified DH `alpha_{i-1}` (rad) for joints 1..7.
pub const DH_ALPHA: [f64; 7] = [
    0.0, -FRAC_PI_2, FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, FRAC_PI_2, FRAC_PI_2,
];
/// Flange offset along link 7's z (m).
pub const FLANGE_D: f64 = 0.107;
/// Joint position limits (rad).
pub const Q_LIMITS: [(f64, f64); 7] = [
    (-2.7437, 2.7437),
    (-1.7837, 1.7837),
    (-2.9007, 2.9007),
    (-3.0421, -0.1518),
    (-2.8065, 2.8065),
    (0.5445, 4.5169),
    (-3.0159, 3.0159),
];
/// Joint velocity limits (rad/s).
pub const QD_LIMITS: [f64; 7] = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26];
/// Joint torque limits (N m).
pub const TAU_LIMITS: [f64; 7] = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0];
/// The "ready" posture: tool pointing down in front of the robot.
pub const Q_READY: [f64; 7] = [
    0.0,
    -FRAC_PI_4,
    0.0,
    -3.0 * FRAC_PI_4,
    0.0,
    FRAC_PI_2,
    FRAC_PI_4,
];

/// One link's inertial: centre of mass (m, link frame), mass (kg), inertia
/// `[xx, yy, zz, xy, xz, yz]` (kg m^2).
#[derive(Debug, Clone, Copy)]
pub struct Inertial {
    /// Centre of mass in the link frame (m).
    pub com: [f64; 3],
    /// Mass (kg).
    pub mass: f64,
    /// `[xx, yy, zz, xy, xz, yz]` (kg m^2).
    pub inertia: [f64; 6],
}

/// Links 0 (base) to 7 (franka_description `robots/fr3/inertials.yaml`).
pub const INERTIALS: [Inertial; 8] = [
    Inertial {
        com: [-0.0172, 0.0004, 0.0745],
        mass: 2.3966,
        inertia: [0.0090, 0.0115, 0.0085, 0.0, 0.0020, 0.0],
    },
    Inertial {
        com: [0.0000004, -0.0181251, -0.0386036],
        mass: 2.9274653,
        inertia: [
            0.0239273, 0.0224822, 0.0063501, 0.0000133, -0.0001140, -0.0019950,
        ],
    },
    Inertial {
        com: [0.0031829, -0.0743222, 0.0088146],
        mass: 2.9355370,
        inertia: [
            0.0419389, 0.0251451, 0.0617021, 0.0002026, 0.0040778, -0.0042252,
        ],
    },
    Inertial {
        com: [0.0407016, -0.0048201, -0.0289731],
        mass: 2.2449014,
        inertia: [
            0.0241014, 0.0197405, 0.0190445, 0.0024047, -0.0028563, -0.0021042,
        ],
    },
    Inertial {
        com: [-0.0459101, 0.0630493, -0.0085188],
        mass: 2.6155956,
        inertia: [
            0.0345300, 0.0288816, 0.0412547, 0.0132255, 0.0101514, -0.0009763,
        ],
    },
    Inertial {
        com: [-0.0016040, 0.0292536, -0.0972966],
        mass: 2.3271208,
        inertia: [
            0.0516103, 0.0478773, 0.0164236, -0.0057152, -0.0035673, 0.0106740,
        ],
    },
    Inertial {
        com: [0.0597131, -0.0410295, -0.0101693],
        mass: 1.8170377,
        inertia: [
            0.0054123, 0.0140583, 0.0160808, 0.0061935, 0.0014219, -0.0013141,
        ],
    },
    Inertial {
        com: [0.0045226, 0.0086262, -0.0161633],
        mass: 0.6271433,
        inertia: [
            0.0002109, 0.0001772, 0.0000599, -0.0000243, 0.0000456, 0.0000874,
        ],
    },
];

/// Reflected rotor inertia per joint (kg m^2), as MuJoCo `armature`. Not published for the FR3;
/// these are the order of the Panda's identified values (large drives on joints 1-4, small on
/// the wrist). A uniform 0.1, as often used, made the wrist joints' rotor inertia dominate the
/// operational-space mass (about 40 kg vertically near the table) and every touch an impact.
pub const ARMATURE: [f64; 7] = [0.05, 0.05, 0.05, 0.05, 0.01, 0.01, 0.01];
/// Viscous joint damping (N m s / rad).
pub const DAMPING: f64 = 0.5;
/// Joint names in MJCF.
pub const JOINTS: [&str; 7] = [
    "fr3_joint1",
    "fr3_joint2",
    "fr3_joint3",
    "fr3_joint4",
    "fr3_joint5",
    "fr3_joint6",
    "fr3_joint7",
];

/// The frame of joint i in its parent's frame (modified DH: `Rx(alpha) Tx(a) Tz(d)`, the joint
/// turning about the new z): position and quaternion `[w, x, y, z]`.
pub fn link_frame(i: usize) -> ([f64; 3], [f64; 4]) {
    let (s, c) = DH_ALPHA[i].sin_cos();
    let d = DH_D[i];
    let pos = [DH_A[i], -s * d, c * d];
    let h = DH_ALPHA[i] * 0.5;
    (pos, [h.cos(), h.sin(), 0.0, 0.0])
}

fn fmt3(v: [f64; 3]) -> String {
    format!("{} {} {}", v[0], v[1], v[2])
}

fn inertial_xml(i: &Inertial) -> String {
    let t = i.inertia;
    format!(
        "<inertial pos=\"{}\" mass=\"{}\" fullinertia=\"{} {} {} {} {} {}\"/>",
        fmt3(i.com),
        i.mass,
        t[0],
        t[1],
        t[2],
        t[3],
        t[4],
        t[5]
    )
}

/// The arm as nested MJCF bodies under the world, base at the origin; `flange_children` is
/// inserted in the flange body (z out of the flange, x rotated so that at `Q_READY` it points
/// along world x).
pub fn arm_xml(flange_children: &str) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        "<body name=\"fr3_link0\" pos=\"0 0 0\">{}",
        inertial_xml(&INERTIALS[0])
    );
    let _ = write!(
        s,
        "<geom class=\"fr3_link\" type=\"cylinder\" size=\"0.09 0.07\" pos=\"0 0 0.07\"/>"
    );
    for i in 0..7 {
        let (pos, q) = link_frame(i);
        let (lo, hi) = Q_LIMITS[i];
        let _ = write!(
            s,
            "<body name=\"fr3_link{}\" pos=\"{}\" quat=\"{} {} {} {}\">{}<joint name=\"{}\" range=\"{lo} {hi}\" armature=\"{}\" damping=\"{DAMPING}\"/>",
            i + 1,
            fmt3(pos),
            q[0],
            q[1],
            q[2],
            q[3],
            inertial_xml(&INERTIALS[i + 1]),
            JOINTS[i],
            ARMATURE[i],
        );
        // A capsule from this joint towards the next one, for the cameras.
        let next = if i < 6 {
            link_frame(i + 1).0
        } else {
            [0.0, 0.0, FLANGE_D]
        };
        let r = if i < 4 { 0.06 } else { 0.045 };
        if next.iter().map(|v| v * v).sum::<f64>() > 1e-6 {
            let _ = write!(
                s,
                "<geom class=\"fr3_link\" type=\"capsule\" fromto=\"0 0 0 {}\" size=\"{r}\"/>",
                fmt3(next)
            );
        } else {
            let _ = write!(s, "<geom class=\"fr3_link\" type=\"sphere\" size=\"{r}\"/>");
        }
    }
    let _ = write!(
        s,
        "<body name=\"flange\" pos=\"0 0 {FLANGE_D}\" quat=\"{} 0 0 {}\">{flange_children}</body>",
        (-std::f64::consts::FRAC_PI_8).cos(),
        (-std::f64::consts::FRAC_PI_8).sin()
    );
    for _ in 0..8 {
        s.push_str("</body>");
    }
    s
}

/// Motor actuators, one per joint, limited to the FR3 torque limits.
pub fn actuators_xml() -> String {
    let mut s = String::from("<actuator>");
    for (j, tau) in JOINTS.iter().zip(TAU_LIMITS) {
        let _ = write!(
            s,
            "<motor name=\"{j}_motor\" joint=\"{j}\" ctrlrange=\"{} {tau}\"/>",
            -tau
        );
    }
    s.push_str("</actuator>");
    s
}
