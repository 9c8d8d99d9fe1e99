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

/// A [`SampleSource`] over a loaded dataset.
#[derive(Debug, Clone)]
pub struct LeRobotSource {
    dataset: Arc<Dataset>,
    horizon: usize,
}

impl LeRobotSource {
    /// Samples with action chunks of `horizon` steps.
    pub fn new(dataset: Arc<Dataset>, horizon: usize) -> Self {
        Self { dataset, horizon }
    }

    /// The dataset.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }
}

impl SampleSource for LeRobotSource {
    fn len(&self) -> usize {
        self.dataset.len()
    }

    fn get(&self, index: usize) -> Result<Sample, CoreError> {
        let d = &*self.dataset;
        if index >= d.len() {
            return Err(CoreError::Source {
                source_name: self.describe(),
                message: format!("sample {index} out of range ({})", d.len()),
            });
        }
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
        format!("LeRobot dataset {}", self.dataset.root().display())
    }
}
