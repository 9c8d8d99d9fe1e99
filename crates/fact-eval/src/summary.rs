//! One evaluation's numbers: success rate with its Wilson interval, ground-truth failure
//! labels, the force-trace diagnosis beside them, durations and forces.

use std::collections::BTreeMap;

use fact_core::TaskId;
use serde::{Deserialize, Serialize};

use crate::diagnose::{Agreement, DiagnoseConfig, diagnose};
use crate::rollout::RolloutRecord;
use crate::stats::{Counts, Z95, wilson};

/// The summary of a set of rollouts of one method on one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Task.
    pub task: TaskId,
    /// Rollouts.
    pub rollouts: u32,
    /// Successes.
    pub successes: u32,
    /// Success rate.
    pub rate: f64,
    /// Wilson 95 % interval of the rate.
    pub ci95: (f64, f64),
    /// Ground-truth failure labels and their counts.
    pub failures: BTreeMap<String, usize>,
    /// Force-trace diagnosis of the failures beside the labels.
    pub diagnosis: Agreement,
    /// Mean duration of successful rollouts (s).
    pub mean_success_duration: Option<f64>,
    /// Mean peak sustained contact force over all rollouts (N).
    pub mean_peak_force: f64,
    /// Median over the failed rollouts of their closest horizontal approach to the entry
    /// point (mm): centimetres mean the policy never found the part. None without failures or
    /// in logs written before it was recorded.
    #[serde(default)]
    pub median_closest_failed_mm: Option<f64>,
}

impl Summary {
    /// Summarise `records` (all of one task).
    pub fn new(task: TaskId, records: &[RolloutRecord], cfg: &DiagnoseConfig) -> Self {
        let n = records.len() as u32;
        let ok: Vec<&RolloutRecord> = records.iter().filter(|r| r.success).collect();
        let counts = Counts::new(ok.len() as u32, n);
        let mut failures = BTreeMap::new();
        let mut diagnosis = Agreement::default();
        for r in records.iter().filter(|r| !r.success) {
            let label = r.failure.as_deref().unwrap_or("other");
            *failures.entry(label.to_string()).or_default() += 1;
            diagnosis.add(diagnose(&r.trace, task, cfg), Some(label));
        }
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        Self {
            task,
            rollouts: n,
            successes: counts.successes,
            rate: if n == 0 { 0.0 } else { counts.rate() },
            ci95: if n == 0 {
                (0.0, 1.0)
            } else {
                wilson(counts, Z95)
            },
            failures,
            diagnosis,
            mean_success_duration: mean(&ok.iter().map(|r| r.duration).collect::<Vec<_>>()),
            mean_peak_force: mean(&records.iter().map(|r| r.peak_force).collect::<Vec<_>>())
                .unwrap_or(0.0),
            median_closest_failed_mm: median(
                records
                    .iter()
                    .filter(|r| !r.success)
                    .filter_map(|r| r.closest_mm)
                    .collect(),
            ),
        }
    }

    /// Successes and trials, for Fisher's test.
    pub fn counts(&self) -> Counts {
        Counts::new(self.successes, self.rollouts)
    }
}

/// The median (the mean of the middle two for an even count); None when empty.
fn median(v: Vec<f64>) -> Option<f64> {
    let mut v: Vec<f32> = v.into_iter().map(|x| x as f32).collect();
    v.sort_by(f32::total_cmp);
    (!v.is_empty()).then(|| fact_core::quantile_sorted(&v, 0.5))
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(Vec::new()), None);
    }
}
