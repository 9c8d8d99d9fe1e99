//! Key insertion: visually identical keys of different lengths, so the lock's seating depth is
//! hidden per episode (14-28 mm) and fully occluded. Past the keyway the blade slides against the
//! tumblers' friction (hidden, 2-5 N); at the seat the last tumbler drops into place, the
//! friction gives way for 0.1 mm (a click of a few milliseconds in the 400 Hz F/T stream) and
//! resumes, and the key slides on through 5 mm of overtravel, beyond which the lock's cam
//! breaks. The lock sits on a spring of hidden stiffness (1-10 kN/m), so the depth a push
//! reaches says little about where the key is. Success is seated and no longer pushing: the push
//! must stop at the click, neither undershooting nor overshooting (the paper's key task). Nothing
//! in the pose marks the seat: the key moves through it as through the tumblers. The push is one
//! stroke: let go (under 1 N for 0.3 s, the same test as success's) between the first tumbler
//! and the seat, and the tumblers' springs snap into the blade's cuts and jam the lock. Without
//! that rule every let-go asked the lock whether the key was home, and an agent that never reads
//! the sensor (push 3 mm, let go, repeat) solved 13 of 20 episodes; the learned force-free
//! policies had found the same strategy (a median of 6-7 let-gos in their successes). Images are
//! blurred with sigma = 2 px, as in the paper.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use fact_core::TaskId;

use super::geometry::Rect;
use super::insertion::{ADAPTOR, Insertion, InsertionSpec};
use super::sample_target;
use crate::robot::Tool;

/// Insertion depth at which the blade meets the tumblers (m).
const PLATE: f64 = 0.008;
/// Sustained force that breaks the lock whatever the key's depth (N).
pub const BREAK_FORCE: f64 = 15.0;
/// The tumblers' friction, uniform (N).
pub const TUMBLER_FRICTION: (f64, f64) = (2.0, 5.0);
/// Overtravel past the seat before the lock breaks (m): about a second of the demonstrator's
/// sliding push (5 mm/s), so that a policy executing 8 actions (0.53 s) of each chunk before it
/// replans can still react to the click (3 mm left the learned policies no time: most of their
/// failures were over-insertions).
pub const OVERTRAVEL: f64 = 0.005;
/// Hidden stiffness of the spring under the lock, uniform (N/m).
const MOUNT_STIFFNESS: (f64, f64) = (1_000.0, 10_000.0);

/// The episode's fixture: layout and hidden seating depth drawn from `rng`.
pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Insertion {
    let pos = sample_target(rng, ws);
    let seat_depth: f64 = rng.random_range(0.014..0.028);
    let travel = seat_depth - PLATE;
    let friction = rng.random_range(TUMBLER_FRICTION.0..TUMBLER_FRICTION.1);
    let mount = rng.random_range(MOUNT_STIFFNESS.0..MOUNT_STIFFNESS.1);
    let brass = "0.8 0.65 0.3 1";
    let tool = Tool {
        geoms: format!(
            "{ADAPTOR}<geom class=\"tool\" type=\"box\" size=\"0.012 0.002 0.01\" pos=\"0 0 0.05\" mass=\"0.01\" rgba=\"{brass}\"/>\
                 <geom class=\"tool\" type=\"box\" size=\"0.004 0.001 0.0145\" pos=\"0 0 0.0745\" mass=\"0.004\" rgba=\"{brass}\"/>\
                 <geom class=\"tool\" type=\"capsule\" fromto=\"-0.003 0 0.089 0.003 0 0.089\" size=\"0.001\" mass=\"0.0005\" rgba=\"{brass}\"/>"
        ),
        tip: 0.090,
    };
    let spec = InsertionSpec {
        task: TaskId::Key,
        tool,
        outer: Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.02,
            hy: 0.02,
        },
        holes: vec![Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.0043,
            hy: 0.0013,
        }],
        top: 0.05,
        plate: PLATE,
        travel,
        friction,
        stop_stiffness: super::insertion::SEAT_STIFFNESS,
        mount: Some(mount),
        seat_click: Some(OVERTRAVEL),
        break_force: BREAK_FORCE,
        blur: 2.0,
        release_to_succeed: true,
        jam_on_release: true,
        rgba: "0.35 0.35 0.38 1",
    };
    Insertion::new(spec, pos)
}
