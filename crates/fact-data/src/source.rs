//! The policy's training samples from a dataset: frame i gives the observation (images, state,
//! the current F/T window and the 30 previous windows of the same episode, the first frame's
//! window repeated before its start, as the simulator does) and the next `horizon` actions,
//! padded past the episode's end.

use std::sync::Arc;

use fact_core::{
    ActionChunk, CoreError, ForceWindow, HISTORY_LEN, Observation, Sample, SampleSource,
};

use crate::image::decode_png;
use crate::reader::Dataset;

/// The frames whose F/T windows make frame `index`'s history, oldest first: the
/// [`HISTORY_LEN`] frames before it, the episode's first frame (`episode_start`) repeated before
/// its start. One rule for the training samples and for anything that reads a history without
/// building the sample (`fact probe force --fall`).
pub fn history_frames(index: usize, episode_start: usize) -> impl Iterator<Item = usize> {
    (0..HISTORY_LEN).map(move |k| (index + k).saturating_sub(HISTORY_LEN).max(episode_start))
}

/// A [`SampleSource`] over one or more loaded datasets (a multi-task pretraining set is the
/// datasets of several tasks, one after the other).
#[derive(Debug, Clone)]
pub struct LeRobotSource {
    datasets: Vec<Arc<Dataset>>,
    /// First sample index of each dataset, and the total at the end.
    starts: Vec<usize>,
    horizon: usize,
    /// Per dataset, the entry point of each episode's object (world frame, m), in the order
    /// of [`Dataset::episodes`], when given ([`LeRobotSource::with_goals`]).
    goals: Option<Vec<Vec<[f64; 3]>>>,
}

impl LeRobotSource {
    /// Samples with action chunks of `horizon` steps from `datasets`, in order.
    pub fn new(datasets: Vec<Arc<Dataset>>, horizon: usize) -> Self {
        let mut starts = vec![0];
        for d in &datasets {
            starts.push(starts.last().copied().unwrap_or(0) + d.len());
        }
        Self {
            datasets,
            starts,
            horizon,
            goals: None,
        }
    }

    /// The same samples, each with its offset from the tool centre point (the state's first
    /// three values) to its episode's object ([`Sample::goal_offset`]): `goals` holds, per
    /// dataset, each episode's object entry point (world frame, m) in episode order, as the
    /// simulator placed it for the episode's seed. Refused when a list's length is not the
    /// dataset's episode count.
    pub fn with_goals(mut self, goals: Vec<Vec<[f64; 3]>>) -> Result<Self, CoreError> {
        if goals.len() != self.datasets.len() {
            return Err(CoreError::Source {
                source_name: self.describe(),
                message: format!(
                    "{} goal lists for {} datasets",
                    goals.len(),
                    self.datasets.len()
                ),
            });
        }
        for (d, g) in self.datasets.iter().zip(&goals) {
            let message = if g.len() != d.episodes().len() {
                format!("{} goals for {} episodes", g.len(), d.episodes().len())
            } else if d.state_dim() < 3 {
                format!(
                    "state width {}: the tool's position (the first three values) is needed",
                    d.state_dim()
                )
            } else {
                continue;
            };
            return Err(CoreError::Source {
                source_name: d.root().display().to_string(),
                message,
            });
        }
        self.goals = Some(goals);
        Ok(self)
    }

    /// The datasets.
    pub fn datasets(&self) -> &[Arc<Dataset>] {
        &self.datasets
    }
}

impl SampleSource for LeRobotSource {
    fn len(&self) -> usize {
        self.starts.last().copied().unwrap_or(0)
    }

    fn get(&self, index: usize) -> Result<Sample, CoreError> {
        if index >= self.len() {
            return Err(CoreError::Source {
                source_name: self.describe(),
                message: format!("sample {index} out of range ({})", self.len()),
            });
        }
        let which = self.starts.partition_point(|&s| s <= index) - 1;
        let d = &*self.datasets[which];
        let index = index - self.starts[which];
        let ep = d.episode_of(index);
        let goal_offset = self.goals.as_ref().map(|g| {
            let (goal, s) = (g[which][d.episode_position(index)], d.state(index));
            [0, 1, 2].map(|k| (goal[k] - f64::from(s[k])) as f32)
        });
        let start = ep.frames.start;
        let window = |f: usize| ForceWindow(d.wrench(f).to_vec());
        let history: Vec<ForceWindow> = history_frames(index, start).map(window).collect();
        let cameras = &d.mapping().cameras;
        let mut images = Vec::with_capacity(cameras.len());
        for (c, cam) in cameras.iter().enumerate() {
            let what = format!("{} frame {index} {}", d.root().display(), cam.key);
            images.push(
                decode_png(d.png(c, index), &what).map_err(|e| CoreError::Source {
                    source_name: self.describe(),
                    message: e.to_string(),
                })?,
            );
        }
        let a = d.action_dim();
        let mut data = vec![0.0; self.horizon * a];
        let mut valid = vec![false; self.horizon];
        for (k, v) in valid.iter_mut().enumerate() {
            let f = index + k;
            if f < ep.frames.end {
                data[k * a..(k + 1) * a].copy_from_slice(d.action(f));
                *v = true;
            }
        }
        Ok(Sample {
            observation: Observation {
                images,
                state: d.state(index).to_vec(),
                wrench: window(index),
                history,
                instruction: ep.task.clone(),
            },
            actions: ActionChunk::new(self.horizon, a, data)?,
            action_valid: valid,
            goal_offset,
        })
    }

    fn describe(&self) -> String {
        let roots: Vec<String> = self
            .datasets
            .iter()
            .map(|d| d.root().display().to_string())
            .collect();
        format!("LeRobot dataset {}", roots.join(" + "))
    }
}
