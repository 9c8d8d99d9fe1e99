//! Plug insertion: a two-pin plug (round 4 mm pins with rounded tips, 19 mm apart, 19 mm long)
//! into a socket whose square holes leave 0.5 mm of clearance. The last 3.5-5.5 mm (hidden; the pins are 19 mm, the plate 13 mm) are a
//! friction fit (hidden force 6-10 N) ending in a stiff stop; success is seated and released, and
//! a push that stays 3-5 N (hidden) above the fit's friction breaks the socket, so seating must
//! be felt. The plug body hides the holes from the wrist camera once close.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use fact_core::TaskId;

use super::geometry::Rect;
use super::insertion::{ADAPTOR, Insertion, InsertionSpec};
use super::sample_target;
use crate::robot::Tool;

/// The fit's friction, uniform (N).
pub const FRICTION: (f64, f64) = (6.0, 10.0);
/// How far above the friction a sustained push breaks the part, uniform (N).
pub const BREAK_MARGIN: (f64, f64) = (3.0, 5.0);

/// The episode's fixture: layout and hidden friction drawn from `rng`.
pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Insertion {
    let pos = sample_target(rng, ws);
    let friction = rng.random_range(FRICTION.0..FRICTION.1);
    let fit_length = rng.random_range(0.0035..0.0055);
    let break_force = friction + rng.random_range(BREAK_MARGIN.0..BREAK_MARGIN.1);
    let pin = |x: f64| {
        format!(
            "<geom class=\"tool\" type=\"capsule\" fromto=\"{x} 0 0.064 {x} 0 0.079\" size=\"0.002\" mass=\"0.005\" rgba=\"0.75 0.7 0.4 1\"/>"
        )
    };
    let tool = Tool {
        geoms: format!(
            "{ADAPTOR}<geom class=\"tool\" type=\"box\" size=\"0.018 0.009 0.011\" pos=\"0 0 0.051\" mass=\"0.05\" rgba=\"0.95 0.95 0.95 1\"/>{}{}",
            pin(-0.0095),
            pin(0.0095)
        ),
        tip: 0.081,
    };
    let hole = |cx: f64| Rect {
        cx,
        cy: 0.0,
        hx: 0.00225,
        hy: 0.00225,
    };
    let spec = InsertionSpec {
        task: TaskId::Plug,
        tool,
        outer: Rect {
            cx: 0.0,
            cy: 0.0,
            hx: 0.03,
            hy: 0.0225,
        },
        holes: vec![hole(-0.0095), hole(0.0095)],
        top: 0.045,
        plate: 0.013,
        travel: fit_length,
        friction,
        stop_stiffness: super::insertion::SEAT_STIFFNESS,
        mount: None,
        seat_click: None,
        break_force,
        blur: 0.0,
        release_to_succeed: true,
        jam_on_release: false,
        rgba: "0.92 0.92 0.9 1",
    };
    Insertion::new(spec, pos)
}
