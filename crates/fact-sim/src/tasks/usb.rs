//! USB insertion: a USB-A plug (12 x 4.5 mm shell, its nose rounded by 1.5 mm) into a port with
//! 0.3 mm clearance (12.3 x 4.8 mm), the last 2.5-4.5 mm (hidden; the shell is 12 mm, the plate 7 mm) a friction fit (hidden 4-8 N) ending
//! in a stiff stop; success is seated and released, and a push that stays 3-5 N (hidden) above the
//! fit's friction breaks the port.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use fact_core::TaskId;

use super::geometry::Rect;
use super::insertion::{ADAPTOR, Insertion, InsertionSpec};
use super::sample_target;
use crate::robot::Tool;

/// The fit's friction, uniform (N).
pub const FRICTION: (f64, f64) = (4.0, 8.0);
/// How far above the friction a sustained push breaks the part, uniform (N).
pub const BREAK_MARGIN: (f64, f64) = (3.0, 5.0);

/// The episode's fixture: layout and hidden friction drawn from `rng`.
pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Insertion {
    let pos = sample_target(rng, ws);
    let friction = rng.random_range(FRICTION.0..FRICTION.1);
    let fit_length = rng.random_range(0.0025..0.0045);
    let break_force = friction + rng.random_range(BREAK_MARGIN.0..BREAK_MARGIN.1);
    let metal = "0.7 0.72 0.75 1";
    let tool = Tool {
        geoms: format!(
            "{ADAPTOR}<geom class=\"tool\" type=\"box\" size=\"0.008 0.004 0.01\" pos=\"0 0 0.05\" mass=\"0.02\" rgba=\"0.1 0.1 0.1 1\"/>\
                 <geom class=\"tool\" type=\"box\" size=\"0.006 0.00225 0.00525\" pos=\"0 0 0.06525\" mass=\"0.005\" rgba=\"{metal}\"/>\
                 <geom class=\"tool\" type=\"capsule\" fromto=\"-0.0045 0.00075 0.0705 0.0045 0.00075 0.0705\" size=\"0.0015\" mass=\"0.0005\" rgba=\"{metal}\"/>\
                 <geom class=\"tool\" type=\"capsule\" fromto=\"-0.0045 -0.00075 0.0705 0.0045 -0.00075 0.0705\" size=\"0.0015\" mass=\"0.0005\" rgba=\"{metal}\"/>"
        ),
        tip: 0.072,
    };
    let spec = InsertionSpec {
        task: TaskId::Usb,
        tool,
        outer: Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.02,
            hy: 0.015,
        },
        holes: vec![Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.00615,
            hy: 0.0024,
        }],
        top: 0.04,
        plate: 0.007,
        travel: fit_length,
        friction,
        stop_stiffness: super::insertion::SEAT_STIFFNESS,
        mount: None,
        seat_click: None,
        break_force,
        blur: 0.0,
        release_to_succeed: true,
        jam_on_release: false,
        rgba: "0.25 0.45 0.3 1",
    };
    Insertion::new(spec, pos)
}
