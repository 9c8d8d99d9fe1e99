//! Success statistics.
//!
//! The paper's p-values are **one-sided** Fisher exact tests (alternative: the method succeeds
//! more often than the baseline): recomputing its 40-rollout counts reproduces every printed
//! value only that way (for example plug, pi0.5 + LN 20/40 against pi0.5 12/40: .055 one-sided,
//! .110 two-sided; key 15/40 against 6/40: .020). The two-sided test sums the
//! probabilities of every table with the same margins that is no more probable than the
//! observed one (with a relative tolerance of 1e-7 for ties, as R and SciPy do).

use serde::{Deserialize, Serialize};

/// Successes out of trials.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Successful rollouts.
    pub successes: u32,
    /// All rollouts.
    pub trials: u32,
}

impl Counts {
    /// Counts, `successes <= trials`.
    pub fn new(successes: u32, trials: u32) -> Self {
        assert!(
            successes <= trials,
            "{successes} successes out of {trials} trials"
        );
        Self { successes, trials }
    }

    /// The success rate (0 for no trials).
    pub fn rate(&self) -> f64 {
        if self.trials == 0 {
            0.0
        } else {
            self.successes as f64 / self.trials as f64
        }
    }
}

/// The standard normal quantile of 0.975: the `z` of a 95 % interval.
pub const Z95: f64 = 1.959963984540054;

/// The Wilson score interval for a success rate at normal quantile `z` ([`Z95`] for 95 %).
pub fn wilson(c: Counts, z: f64) -> (f64, f64) {
    if c.trials == 0 {
        return (0.0, 1.0);
    }
    let n = c.trials as f64;
    let p = c.rate();
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

fn ln_factorial(n: u32) -> f64 {
    (2..=n).map(|k| (k as f64).ln()).sum()
}

fn ln_choose(n: u32, k: u32) -> f64 {
    ln_factorial(n) - ln_factorial(k) - ln_factorial(n - k)
}

/// The hypergeometric table: for the method's successes `x`, the probability of the table with
/// the observed margins, over the support of `x`.
fn tables(method: Counts, baseline: Counts) -> (u32, Vec<f64>) {
    let (n1, n2) = (method.trials, baseline.trials);
    let k = method.successes + baseline.successes;
    let lo = k.saturating_sub(n2);
    let hi = k.min(n1);
    let denom = ln_choose(n1 + n2, k);
    let probs = (lo..=hi)
        .map(|x| (ln_choose(n1, x) + ln_choose(n2, k - x) - denom).exp())
        .collect();
    (lo, probs)
}

/// One-sided Fisher exact test, alternative: `method` succeeds more often than `baseline`.
/// The probability of tables at least as favourable to the method as the observed one.
pub fn fisher_one_sided(method: Counts, baseline: Counts) -> f64 {
    let (lo, probs) = tables(method, baseline);
    let at = (method.successes - lo) as usize;
    probs[at..].iter().sum::<f64>().min(1.0)
}

/// Two-sided Fisher exact test: the probability of every table with the observed margins that
/// is no more probable than the observed one.
pub fn fisher_two_sided(method: Counts, baseline: Counts) -> f64 {
    let (lo, probs) = tables(method, baseline);
    let observed = probs[(method.successes - lo) as usize];
    probs
        .iter()
        .filter(|&&p| p <= observed * (1.0 + 1e-7))
        .sum::<f64>()
        .min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c40(k: u32) -> Counts {
        Counts::new(k, 40)
    }

    #[test]
    fn reproduces_the_papers_p_values_one_sided() {
        // (method, pi0.5 baseline, printed p) from the paper's tables; reference values from
        // SciPy 1.x `fisher_exact(..., alternative="greater")`.
        let cases = [
            (20, 12, 0.054754262093, ".055"),
            (19, 15, 0.248883200480, ".249"),
            (35, 40, 1.0, "1.00"),
            (15, 6, 0.020304603937, ".020"),
            (23, 12, 0.011787758429, ".012"),
            (17, 6, 0.006275145806, ".006"),
            (10, 15, 0.926442621460, ".926"),
        ];
        for (m, b, want, printed) in cases {
            let p = fisher_one_sided(c40(m), c40(b));
            assert!((p - want).abs() < 1e-11, "{m}/40 vs {b}/40: {p} vs {want}");
            assert_eq!(
                format!("{:.3}", p).trim_start_matches('0'),
                printed.trim_start_matches('0').replace("1.00", "1.000")
            );
        }
    }

    #[test]
    fn two_sided_by_hand_and_against_scipy() {
        // 3/3 vs 0/3: the observed table has probability 1/20, and so does its mirror.
        assert!((fisher_one_sided(Counts::new(3, 3), Counts::new(0, 3)) - 0.05).abs() < 1e-14);
        assert!((fisher_two_sided(Counts::new(3, 3), Counts::new(0, 3)) - 0.10).abs() < 1e-14);
        let cases = [
            (20, 12, 0.109508524187),
            (19, 15, 0.497766400960),
            (35, 40, 0.054742725629),
            (10, 15, 0.334765549052),
        ];
        for (m, b, want) in cases {
            let p = fisher_two_sided(c40(m), c40(b));
            assert!((p - want).abs() < 1e-11, "{m}/40 vs {b}/40: {p} vs {want}");
        }
        let p = fisher_two_sided(Counts::new(7, 10), Counts::new(2, 10));
        assert!((p - 0.069778518695).abs() < 1e-11, "{p}");
        // Symmetric in the two methods, and never above 1.
        assert_eq!(
            fisher_two_sided(c40(5), c40(30)),
            fisher_two_sided(c40(30), c40(5))
        );
        assert!((fisher_two_sided(c40(12), c40(12)) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn wilson_against_scipy() {
        // SciPy `binomtest(k, n).proportion_ci(0.95, method="wilson")`.
        let (lo, hi) = wilson(Counts::new(5, 10), Z95);
        assert!(
            (lo - 0.2365931).abs() < 1e-7 && (hi - 0.7634069).abs() < 1e-7,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(Counts::new(0, 40), Z95);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.0876216).abs() < 1e-7, "{hi}");
        let (lo, hi) = wilson(Counts::new(40, 40), Z95);
        assert!((lo - 0.9123784).abs() < 1e-7 && hi == 1.0, "{lo}");
    }
}
