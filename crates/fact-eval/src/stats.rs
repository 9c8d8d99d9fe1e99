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

/// The hypergeometric table: for the method's successes `x`, the probability of the table with
/// the observed margins, over the support of `x`.
fn tables(method: Counts, baseline: Counts) -> (u32, Vec<f64>) {
    let (n1, n2) = (method.trials, baseline.trials);
    let lf = LnFactorials::new(n1 + n2);
    let k = method.successes + baseline.successes;
    let lo = k.saturating_sub(n2);
    let hi = k.min(n1);
    let probs = (lo..=hi).map(|x| lf.hypergeometric(n1, n2, k, x)).collect();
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

/// `ln k!` for `k` in `0..=n`, one table for many binomial coefficients.
struct LnFactorials(Vec<f64>);

impl LnFactorials {
    fn new(n: u32) -> Self {
        let mut t = Vec::with_capacity(n as usize + 1);
        let mut acc = 0.0;
        t.push(0.0);
        for k in 1..=n {
            acc += (k as f64).ln();
            t.push(acc);
        }
        Self(t)
    }

    fn choose(&self, n: u32, k: u32) -> f64 {
        self.0[n as usize] - self.0[k as usize] - self.0[(n - k) as usize]
    }

    /// The probability that `x` of `k` successes fall in the first group, `n1` and `n2` trials
    /// (the hypergeometric law behind Fisher's test).
    fn hypergeometric(&self, n1: u32, n2: u32, k: u32, x: u32) -> f64 {
        (self.choose(n1, x) + self.choose(n2, k - x) - self.choose(n1 + n2, k)).exp()
    }

    /// The Binomial(`n`, `p`) probabilities of 0..=n successes.
    fn binomial(&self, n: u32, p: f64) -> Vec<f64> {
        (0..=n)
            .map(|k| {
                if p <= 0.0 {
                    f64::from(u8::from(k == 0))
                } else if p >= 1.0 {
                    f64::from(u8::from(k == n))
                } else {
                    (self.choose(n, k) + k as f64 * p.ln() + (n - k) as f64 * (-p).ln_1p()).exp()
                }
            })
            .collect()
    }
}

/// The exact power of the one-sided Fisher test ([`fisher_one_sided`]) at level `alpha`: the
/// probability that `n_method` rollouts of a method succeeding at rate `p_method`, against
/// `n_baseline` rollouts of a baseline at `p_baseline`, give p < `alpha`. Summed over every
/// pair of outcomes, not simulated. It says how often a rerun with other evaluation seeds
/// would show a difference of that size: a comparison at a power of a third shows it once in
/// three reruns, so one significant run at that power is partly luck. Rates outside [0, 1]
/// are clamped.
pub fn fisher_power(
    p_method: f64,
    n_method: u32,
    p_baseline: f64,
    n_baseline: u32,
    alpha: f64,
) -> f64 {
    let (n1, n2) = (n_method, n_baseline);
    let lf = LnFactorials::new(n1 + n2);
    let fa = lf.binomial(n1, p_method.clamp(0.0, 1.0));
    let fb = lf.binomial(n2, p_baseline.clamp(0.0, 1.0));
    let mut power = 0.0;
    // For each total of successes k the test's p falls as the method's share x grows, so the
    // rejection region is x >= the first x whose upper tail is below alpha.
    for k in 0..=n1 + n2 {
        let lo = k.saturating_sub(n2);
        let hi = k.min(n1);
        let mut tail = 0.0;
        let mut first = None;
        for x in (lo..=hi).rev() {
            tail += lf.hypergeometric(n1, n2, k, x);
            if tail < alpha {
                first = Some(x);
            } else {
                break;
            }
        }
        if let Some(first) = first {
            power += (first..=hi)
                .map(|x| fa[x as usize] * fb[(k - x) as usize])
                .sum::<f64>();
        }
    }
    power.min(1.0)
}

/// The fewest rollouts per arm (up to `max`) at which [`fisher_power`] reaches `target`, with
/// that power; `None` if `max` rollouts do not reach it (equal rates never do). The power of a
/// discrete test is not monotone in the rollouts (it can dip by a point or two from one count
/// to the next), so this is found by doubling and then bisection: a count at which the target
/// is reached, within a few rollouts of the first.
pub fn rollouts_for_power(
    p_method: f64,
    p_baseline: f64,
    target: f64,
    alpha: f64,
    max: u32,
) -> Option<(u32, f64)> {
    if p_method <= p_baseline && target > alpha {
        // A method no better than its baseline rejects at most at the test's level.
        return None;
    }
    let power = |n: u32| fisher_power(p_method, n, p_baseline, n, alpha);
    let mut hi = 1u32;
    while power(hi) < target {
        if hi >= max {
            return None;
        }
        hi = (hi * 2).min(max);
    }
    let mut lo = hi / 2;
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if power(mid) >= target {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some((hi, power(hi)))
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

    #[test]
    fn fisher_power_against_brute_force_and_known_values() {
        // Brute force: every pair of outcomes, its probability, and the test's own p.
        let brute = |pa: f64, na: u32, pb: f64, nb: u32| {
            let lf = LnFactorials::new(na + nb);
            let (fa, fb) = (lf.binomial(na, pa), lf.binomial(nb, pb));
            let mut s = 0.0;
            for a in 0..=na {
                for b in 0..=nb {
                    if fisher_one_sided(Counts::new(a, na), Counts::new(b, nb)) < 0.05 {
                        s += fa[a as usize] * fb[b as usize];
                    }
                }
            }
            s
        };
        for (pa, na, pb, nb) in [
            (0.525, 40, 0.3, 40),
            (0.309, 40, 0.172, 40),
            (0.6, 12, 0.2, 9),
            (0.3, 20, 0.3, 20),
            (1.0, 5, 0.0, 5),
        ] {
            let p = fisher_power(pa, na, pb, nb, 0.05);
            let want = brute(pa, na, pb, nb);
            assert!(
                (p - want).abs() < 1e-12,
                "{pa} {na} {pb} {nb}: {p} vs {want}"
            );
        }
        // Values the fall probe's report quoted from its own Python (rollouts.py power).
        assert!((fisher_power(0.309, 40, 0.172, 40, 0.05) - 0.33).abs() < 0.005);
        assert!((fisher_power(0.525, 40, 0.30, 40, 0.05) - 0.56).abs() < 0.005);
        // Equal rates reject at most at the test's level (the exact test is conservative);
        // 5 of 5 against 0 of 5 always rejects (p = 1/252).
        assert!(fisher_power(0.3, 40, 0.3, 40, 0.05) < 0.05);
        assert!((fisher_power(1.0, 5, 0.0, 5, 0.05) - 1.0).abs() < 1e-12);
        // More rollouts, more power, for a real difference.
        assert!(fisher_power(0.5, 160, 0.3, 160, 0.05) > fisher_power(0.5, 40, 0.3, 40, 0.05));
    }

    #[test]
    fn rollouts_for_power_reaches_its_target() {
        let (n, p) = rollouts_for_power(0.5, 0.3, 0.8, 0.05, 10_000).unwrap();
        assert!(p >= 0.8, "{n} {p}");
        assert!(
            fisher_power(0.5, n - 3, 0.3, n - 3, 0.05) < 0.8,
            "{n} is not near the first"
        );
        assert_eq!(rollouts_for_power(0.3, 0.3, 0.8, 0.05, 500), None);
        assert_eq!(rollouts_for_power(0.2, 0.3, 0.8, 0.05, 500), None);
    }
}
