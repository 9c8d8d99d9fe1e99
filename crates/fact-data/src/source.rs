//! The policy's training samples from a dataset: frame i gives the observation (images, state,
//! the current F/T window and the 30 previous windows of the same episode, the first frame's
//! window repeated before its start, as the simulator does) and the next `horizon` actions,
//! padded past the episode's end.

use std::sync::Arc;

use fact_core::{
    ActionChunk, CoreError, ForceWindow, HISTORY_LEN, Observation, Sample, SampleSource,
};

use crate::format::CAMERAS;
use crate::image::decode_png;
use crate::reader::Dataset;

/// A [`SampleSource`] over one or more loaded datasets (a multi-task pretraining set is the
/// datasets of several tasks, one after the other).
#[derive(Debug, Clone)]
pub struct LeRobotSource {
    datasets: Vec<Arc<Dataset>>,
    /// First sample index of each dataset, and the total at the end.
    starts: Vec<usize>,
    horizon: usize,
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
        }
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
        let start = ep.frames.start;
        let window = |f: usize| ForceWindow(d.wrench(f).to_vec());
        let history: Vec<ForceWindow> = (0..HISTORY_LEN)
            .map(|k| window((index + k).saturating_sub(HISTORY_LEN).max(start)))
            .collect();
        let mut images = Vec::with_capacity(CAMERAS.len());
        for (c, cam) in CAMERAS.iter().enumerate() {
            let what = format!("{} frame {index} {cam}", d.root().display());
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
