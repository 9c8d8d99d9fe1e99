//! Board erasing: a mark drawn at a random place on a whiteboard; the eraser removes ink where
//! its pad slides over it with enough force (full effect from 4 N, none below 1 N). Success
//! when at least 95 % is erased; a contact force above 20 N fails (the band's upper edge).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use fact_core::TaskId;
use fact_mujoco::{Data, Model, ObjKind};

use super::geometry::Rect;
use super::insertion::ADAPTOR;
use super::{FailureMode, Goal, Status, Task, ToolContact, sample_target};
use crate::SimError;
use crate::math::V3;
use crate::robot::Tool;

/// Board top height (m).
const TOP: f64 = 0.01;
/// Ink cell size (m).
const CELL: f64 = 0.0025;
/// Force from which erasing is fully effective (N): the band's lower edge.
pub const FORCE_LOW: f64 = 4.0;
/// Force above which the task fails (N): the band's upper edge.
pub const FORCE_HIGH: f64 = 20.0;
/// Sliding distance at full force that removes a cell's ink (m).
const ERASE_LENGTH: f64 = 0.02;
/// Pad half sizes (m).
const PAD: [f64; 2] = [0.03, 0.015];

/// The erasing task for one episode.
#[derive(Debug, Clone)]
pub struct Erase {
    mark: Rect,
    nx: usize,
    ny: usize,
    ink: Vec<f32>,
    initial: f64,
    goal: Goal,
    board: usize,
    touched: bool,
    contact_time: f64,
    force_time: f64,
    last_tcp: Option<V3>,
    status: Status,
}

impl Erase {
    /// Mark position and size drawn from `rng`.
    pub fn sample(rng: &mut ChaCha8Rng, ws: &super::Workspace) -> Self {
        let c = sample_target(rng, ws);
        let half_len: f64 = rng.random_range(0.03..0.05);
        let half_width: f64 = rng.random_range(0.0075..0.0125);
        let mark = Rect {
            cx: c[0],
            cy: c[1],
            hx: half_width,
            hy: half_len,
        };
        let nx = (2.0 * half_width / CELL).ceil() as usize;
        let ny = (2.0 * half_len / CELL).ceil() as usize;
        let ink = vec![1.0; nx * ny];
        Self {
            mark,
            nx,
            ny,
            initial: ink.len() as f64,
            ink,
            goal: Goal {
                entry: [c[0], c[1] - half_len, TOP],
                path: vec![[c[0], c[1] + half_len, TOP]],
            },
            board: 0,
            touched: false,
            contact_time: 0.0,
            force_time: 0.0,
            last_tcp: None,
            status: Status::Running,
        }
    }

    /// Share of the ink still on the board.
    pub fn remaining(&self) -> f64 {
        self.ink.iter().map(|&v| v as f64).sum::<f64>() / self.initial
    }

    fn cell_at(&self, x: f64, y: f64) -> Option<usize> {
        let ix = ((x - (self.mark.cx - self.mark.hx)) / CELL).floor();
        let iy = ((y - (self.mark.cy - self.mark.hy)) / CELL).floor();
        if ix < 0.0 || iy < 0.0 || ix as usize >= self.nx || iy as usize >= self.ny {
            return None;
        }
        Some(iy as usize * self.nx + ix as usize)
    }
}

impl Task for Erase {
    fn id(&self) -> TaskId {
        TaskId::Erase
    }

    fn tool(&self) -> Tool {
        Tool {
            geoms: format!(
                "{ADAPTOR}<geom class=\"tool\" type=\"box\" size=\"0.025 0.012 0.012\" pos=\"0 0 0.052\" mass=\"0.04\" rgba=\"0.2 0.35 0.6 1\"/>\
                 <geom class=\"tool\" type=\"box\" size=\"{} {} 0.004\" pos=\"0 0 0.068\" mass=\"0.01\" friction=\"0.5 0.005 0.0001\" rgba=\"0.3 0.3 0.3 1\"/>",
                PAD[0], PAD[1]
            ),
            tip: 0.072,
        }
    }

    fn objects_xml(&self) -> String {
        format!(
            "<body name=\"erase_board\" pos=\"0.5 0 0\"><geom name=\"erase_board\" class=\"fixture\" type=\"box\" pos=\"0 0 {}\" size=\"0.2 0.25 {}\" friction=\"0.5 0.005 0.0001\" rgba=\"0.96 0.96 0.96 1\"/></body>",
            TOP * 0.5,
            TOP * 0.5
        )
    }

    fn bind(&mut self, model: &Model) -> Result<(), SimError> {
        self.board = model.id(ObjKind::Geom, "erase_board")?;
        Ok(())
    }

    fn after_step(&mut self, _data: &Data, contact: &ToolContact, tcp: V3, dt: f64) {
        let last = self.last_tcp.replace(tcp);
        if self.status.done() {
            return;
        }
        let on_board = contact.geoms.contains(&self.board);
        if !on_board {
            return;
        }
        self.touched = true;
        let f = contact.force[2].max(0.0);
        self.contact_time += dt;
        self.force_time += f * dt;
        if contact.sustained > FORCE_HIGH {
            self.status = Status::Failed(FailureMode::Force);
            return;
        }
        let Some(last) = last else { return };
        let slide = ((tcp[0] - last[0]).powi(2) + (tcp[1] - last[1]).powi(2)).sqrt();
        let effect = ((f - 1.0) / (FORCE_LOW - 1.0)).clamp(0.0, 1.0);
        if effect <= 0.0 || slide <= 0.0 {
            return;
        }
        let loss = (effect * slide / ERASE_LENGTH) as f32;
        let x0 = self.mark.cx - self.mark.hx;
        let y0 = self.mark.cy - self.mark.hy;
        for iy in 0..self.ny {
            let y = y0 + (iy as f64 + 0.5) * CELL;
            if (y - tcp[1]).abs() > PAD[1] {
                continue;
            }
            for ix in 0..self.nx {
                let x = x0 + (ix as f64 + 0.5) * CELL;
                if (x - tcp[0]).abs() <= PAD[0] {
                    let c = &mut self.ink[iy * self.nx + ix];
                    *c = (*c - loss).max(0.0);
                }
            }
        }
        if self.remaining() <= 0.05 {
            self.status = Status::Success;
        }
    }

    fn status(&self) -> Status {
        self.status
    }

    fn timeout_failure(&self) -> FailureMode {
        if !self.touched {
            FailureMode::Approach
        } else if self.contact_time > 0.0 && self.force_time / self.contact_time < FORCE_LOW {
            FailureMode::Force
        } else {
            FailureMode::Precision
        }
    }

    fn goal(&self) -> &Goal {
        &self.goal
    }

    fn progress(&self) -> f64 {
        1.0 - self.remaining()
    }

    fn shade(&self, geom: usize, p: V3) -> Option<[f32; 3]> {
        if geom != self.board {
            return None;
        }
        let ink = self.cell_at(p[0], p[1]).map(|i| self.ink[i])?;
        let white = [0.96f32, 0.96, 0.96];
        let blue = [0.1f32, 0.2, 0.7];
        Some([0, 1, 2].map(|k| white[k] + (blue[k] - white[k]) * ink))
    }
}
