//! MJCF building blocks for the fixtures: boxes, and plates with rectangular holes.

/// An axis-aligned rectangle in a fixture's frame: centre and half sizes (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Centre x.
    pub cx: f64,
    /// Centre y.
    pub cy: f64,
    /// Half size along x.
    pub hx: f64,
    /// Half size along y.
    pub hy: f64,
}

impl Rect {
    /// The smallest rectangle holding all of `rects`, grown by `margin` on every side.
    pub fn bounding(rects: &[Rect], margin: f64) -> Rect {
        let x0 = rects
            .iter()
            .map(|r| r.cx - r.hx)
            .fold(f64::INFINITY, f64::min)
            - margin;
        let x1 = rects
            .iter()
            .map(|r| r.cx + r.hx)
            .fold(f64::NEG_INFINITY, f64::max)
            + margin;
        let y0 = rects
            .iter()
            .map(|r| r.cy - r.hy)
            .fold(f64::INFINITY, f64::min)
            - margin;
        let y1 = rects
            .iter()
            .map(|r| r.cy + r.hy)
            .fold(f64::NEG_INFINITY, f64::max)
            + margin;
        Rect {
            cx: 0.5 * (x0 + x1),
            cy: 0.5 * (y0 + y1),
            hx: 0.5 * (x1 - x0),
            hy: 0.5 * (y1 - y0),
        }
    }

    /// The x and y extents.
    fn spans(&self) -> ((f64, f64), (f64, f64)) {
        (
            (self.cx - self.hx, self.cx + self.hx),
            (self.cy - self.hy, self.cy + self.hy),
        )
    }

    /// A box geom over this rectangle between heights `z`.
    pub fn box_geom(&self, class: &str, rgba: &str, z: (f64, f64)) -> String {
        let (x, y) = self.spans();
        box_geom(class, rgba, x, y, z)
    }
}

/// A hollow housing over `outer`: a solid base up to `z[0]`, walls around `cavity` from `z[0]`
/// to `z[1]`, and a top plate from `z[1]` to `z[2]` with `holes` through it.
pub fn housing(
    class: &str,
    rgba: &str,
    outer: Rect,
    cavity: Rect,
    holes: &[Rect],
    z: [f64; 3],
) -> String {
    let mut s = outer.box_geom(class, rgba, (0.0, z[0]));
    s.push_str(&plate_with_holes(
        class,
        rgba,
        outer,
        &[cavity],
        (z[0], z[1]),
    ));
    s.push_str(&plate_with_holes(class, rgba, outer, holes, (z[1], z[2])));
    s
}

/// A box geom spanning `[x0, x1] x [y0, y1] x [z0, z1]`.
pub fn box_geom(class: &str, rgba: &str, x: (f64, f64), y: (f64, f64), z: (f64, f64)) -> String {
    format!(
        "<geom class=\"{class}\" type=\"box\" pos=\"{} {} {}\" size=\"{} {} {}\" rgba=\"{rgba}\"/>",
        0.5 * (x.0 + x.1),
        0.5 * (y.0 + y.1),
        0.5 * (z.0 + z.1),
        0.5 * (x.1 - x.0),
        0.5 * (y.1 - y.0),
        0.5 * (z.1 - z.0)
    )
}

/// A plate over `outer` between heights `z`, with rectangular `holes` that share one y band,
/// as the boxes around them.
pub fn plate_with_holes(
    class: &str,
    rgba: &str,
    outer: Rect,
    holes: &[Rect],
    z: (f64, f64),
) -> String {
    let mut s = String::new();
    let (x0, x1) = (outer.cx - outer.hx, outer.cx + outer.hx);
    let (y0, y1) = (outer.cy - outer.hy, outer.cy + outer.hy);
    let hy0 = holes
        .iter()
        .map(|h| h.cy - h.hy)
        .fold(f64::INFINITY, f64::min);
    let hy1 = holes
        .iter()
        .map(|h| h.cy + h.hy)
        .fold(f64::NEG_INFINITY, f64::max);
    s.push_str(&box_geom(class, rgba, (x0, x1), (y0, hy0), z));
    s.push_str(&box_geom(class, rgba, (x0, x1), (hy1, y1), z));
    let mut sorted: Vec<Rect> = holes.to_vec();
    sorted.sort_by(|a, b| a.cx.total_cmp(&b.cx));
    let mut x = x0;
    for h in &sorted {
        if h.cx - h.hx > x + 1e-9 {
            s.push_str(&box_geom(class, rgba, (x, h.cx - h.hx), (hy0, hy1), z));
        }
        // Fill the band above and below a hole that is narrower than the band.
        if h.cy - h.hy > hy0 + 1e-9 {
            s.push_str(&box_geom(
                class,
                rgba,
                (h.cx - h.hx, h.cx + h.hx),
                (hy0, h.cy - h.hy),
                z,
            ));
        }
        if h.cy + h.hy < hy1 - 1e-9 {
            s.push_str(&box_geom(
                class,
                rgba,
                (h.cx - h.hx, h.cx + h.hx),
                (h.cy + h.hy, hy1),
                z,
            ));
        }
        x = h.cx + h.hx;
    }
    if x1 > x + 1e-9 {
        s.push_str(&box_geom(class, rgba, (x, x1), (hy0, hy1), z));
    }
    s
}
