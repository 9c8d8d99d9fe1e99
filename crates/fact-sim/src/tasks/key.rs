//! Key insertion: visually identical keys, the lock's seating depth hidden per episode (16-26 mm)
//! and fully occluded; tumbler friction along the way and a hard stop at the seat. Success is
//! seated and no longer pushing; pushing past 20 N at the stop breaks the lock. Images are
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

/// The episode's fixture: layout and hidden seating depth drawn from `rng`.
pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Insertion {
    let pos = sample_target(rng, ws);
    let seat_depth: f64 = rng.random_range(0.016..0.026);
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
        travel: seat_depth - PLATE,
        friction: 2.5,
        break_force: 20.0,
        blur: 2.0,
        release_to_succeed: true,
        rgba: "0.35 0.35 0.38 1",
    };
    Insertion::new(spec, pos)
}
