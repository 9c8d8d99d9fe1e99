//! Noise-level schedules: the distribution the trainer draws the flow time tau from.
//!
//! tau = 1 is pure noise and tau = 0 the clean action chunk (see `flow.rs`). The paper's
//! diagnostic is how much probability mass falls in the contact-correction regime tau < 0.2:
//! 8.9 % under openpi's Beta(1.5, 1), 54.5 % under the Logit-Normal with m = 1.5, s = 1.

mod special;

use crate::PolicyError;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

pub use special::{ln_gamma, normal_cdf, regularized_incomplete_beta};

/// A distribution of the flow-matching time tau on (0, 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum NoiseSchedule {
    /// `tau = Beta(alpha, beta) * scale + offset` (openpi: 1.5, 1.0, 0.999, 0.001).
    Beta {
        /// First shape parameter.
        alpha: f64,
        /// Second shape parameter.
        beta: f64,
        /// Multiplier applied to the Beta draw.
        #[serde(default = "default_scale")]
        scale: f64,
        /// Offset added after scaling, keeps tau away from 0.
        #[serde(default = "default_offset")]
        offset: f64,
    },
    /// `tau = sigmoid(s z - m)`, `z ~ N(0, 1)` (FACT: m = 1.5, s = 1).
    LogitNormal {
        /// Location: larger m moves mass toward tau = 0.
        m: f64,
        /// Scale.
        s: f64,
    },
    /// `tau ~ U(0, 1)`.
    Uniform,
    /// A mixture of the Logit-Normal and a share of pi0.5's Beta draws ([`LnBeta`]).
    LnBeta(LnBeta),
}

/// A mixture schedule, not in the paper: with probability `share` tau is drawn from pi0.5's
/// Beta(alpha, beta) (scaled by 0.999 and offset by 0.001, as [`NoiseSchedule::pi05`]),
/// otherwise from the Logit-Normal `sigmoid(s z - m)`. It keeps most of the Logit-Normal's mass
/// near tau = 0 and gives back a share of the noisy times that Beta trains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LnBeta {
    /// Probability of a Beta draw, in [0, 1].
    pub share: f64,
    /// Location of the Logit-Normal part.
    pub m: f64,
    /// Scale of the Logit-Normal part.
    pub s: f64,
    /// First shape parameter of the Beta part.
    #[serde(default = "default_alpha")]
    pub alpha: f64,
    /// Second shape parameter of the Beta part.
    #[serde(default = "default_beta")]
    pub beta: f64,
}

/// pi0.5's Beta shape parameters (the [`NoiseSchedule::pi05`] schedule, and a mixture's Beta
/// part where a config leaves them out).
fn default_alpha() -> f64 {
    1.5
}
fn default_beta() -> f64 {
    1.0
}

impl LnBeta {
    /// FACT's Logit-Normal (m = 1.5, s = 1) with `share` of pi0.5's Beta(1.5, 1) draws.
    pub fn fact(share: f64) -> Self {
        Self {
            share,
            m: 1.5,
            s: 1.0,
            alpha: default_alpha(),
            beta: default_beta(),
        }
    }

    /// The two parts, each with its weight: (1 - share, Logit-Normal), (share, Beta).
    fn parts(&self) -> [(f64, NoiseSchedule); 2] {
        [
            (
                1.0 - self.share,
                NoiseSchedule::LogitNormal {
                    m: self.m,
                    s: self.s,
                },
            ),
            (
                self.share,
                NoiseSchedule::Beta {
                    alpha: self.alpha,
                    beta: self.beta,
                    scale: default_scale(),
                    offset: default_offset(),
                },
            ),
        ]
    }

    /// The parts' values of `f`, weighted: a density, a probability or a mean of the mixture.
    fn mix(&self, f: impl Fn(&NoiseSchedule) -> f64) -> f64 {
        self.parts().iter().map(|(w, p)| w * f(p)).sum()
    }
}

fn default_scale() -> f64 {
    0.999
}
fn default_offset() -> f64 {
    0.001
}

impl Default for NoiseSchedule {
    fn default() -> Self {
        Self::pi05()
    }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

fn logit(x: f64) -> f64 {
    (x / (1.0 - x)).ln()
}

impl NoiseSchedule {
    /// openpi's default: Beta(1.5, 1) * 0.999 + 0.001.
    pub fn pi05() -> Self {
        Self::Beta {
            alpha: default_alpha(),
            beta: default_beta(),
            scale: default_scale(),
            offset: default_offset(),
        }
    }

    /// FACT's Logit-Normal with m = 1.5, s = 1.
    pub fn fact() -> Self {
        Self::LogitNormal { m: 1.5, s: 1.0 }
    }

    /// Parse a short name: `beta`, `beta:A,B`, `ln`, `logit-normal`, `ln:M`, `ln:M,S`, `uniform`,
    /// `ln+beta:SHARE` (FACT's Logit-Normal with a share of pi0.5's Beta draws) or
    /// `ln+beta:SHARE,M,S`.
    pub fn parse(text: &str) -> Result<Self, PolicyError> {
        let (name, args) = match text.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (text, None),
        };
        let bad = |m: String| PolicyError::Schedule(m);
        let nums = |a: &str| -> Result<Vec<f64>, PolicyError> {
            a.split(',')
                .map(|v| {
                    v.trim()
                        .parse::<f64>()
                        .map_err(|_| bad(format!("schedule {text:?}: {v:?} is not a number")))
                })
                .collect()
        };
        let sched = match (name.trim().to_ascii_lowercase().as_str(), args) {
            ("beta", None) => Self::pi05(),
            ("beta", Some(a)) => match nums(a)?.as_slice() {
                [alpha, beta] => Self::Beta {
                    alpha: *alpha,
                    beta: *beta,
                    scale: default_scale(),
                    offset: default_offset(),
                },
                _ => return Err(bad(format!("schedule {text:?}: beta takes ALPHA,BETA"))),
            },
            ("ln" | "logit-normal" | "logit_normal" | "logitnormal", None) => Self::fact(),
            ("ln" | "logit-normal" | "logit_normal" | "logitnormal", Some(a)) => {
                match nums(a)?.as_slice() {
                    [m] => Self::LogitNormal { m: *m, s: 1.0 },
                    [m, s] => Self::LogitNormal { m: *m, s: *s },
                    _ => return Err(bad(format!("schedule {text:?}: ln takes M or M,S"))),
                }
            }
            ("uniform", None) => Self::Uniform,
            ("ln+beta", Some(a)) => match nums(a)?.as_slice() {
                [share] => Self::LnBeta(LnBeta::fact(*share)),
                [share, m, s] => Self::LnBeta(LnBeta {
                    m: *m,
                    s: *s,
                    ..LnBeta::fact(*share)
                }),
                _ => {
                    return Err(bad(format!(
                        "schedule {text:?}: ln+beta takes SHARE or SHARE,M,S"
                    )));
                }
            },
            _ => {
                return Err(PolicyError::UnknownName {
                    kind: "schedule",
                    name: text.to_string(),
                    choices: "beta, beta:A,B, ln, ln:M, ln:M,S, uniform, ln+beta:SHARE or ln+beta:SHARE,M,S",
                });
            }
        };
        sched.validate()?;
        Ok(sched)
    }

    /// Check parameters; the error names the field and value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad = |m: String| Err(PolicyError::Schedule(m));
        match *self {
            Self::Beta {
                alpha,
                beta,
                scale,
                offset,
            } => {
                if !(alpha > 0.0 && alpha.is_finite()) {
                    return bad(format!("schedule.alpha must be > 0, got {alpha}"));
                }
                if !(beta > 0.0 && beta.is_finite()) {
                    return bad(format!("schedule.beta must be > 0, got {beta}"));
                }
                if !(scale > 0.0 && offset >= 0.0 && scale + offset <= 1.0 + 1e-12) {
                    return bad(format!(
                        "schedule.scale and offset must map [0, 1] into [0, 1], got scale {scale}, offset {offset}"
                    ));
                }
            }
            Self::LogitNormal { m, s } => {
                if !m.is_finite() {
                    return bad(format!("schedule.m must be finite, got {m}"));
                }
                if !(s > 0.0 && s.is_finite()) {
                    return bad(format!("schedule.s must be > 0, got {s}"));
                }
            }
            Self::Uniform => {}
            Self::LnBeta(mix) => {
                if !(0.0..=1.0).contains(&mix.share) {
                    return bad(format!(
                        "schedule.share must be in [0, 1], got {}",
                        mix.share
                    ));
                }
                for (_, part) in mix.parts() {
                    part.validate()?;
                }
            }
        }
        Ok(())
    }

    /// A label for tables and plots, e.g. `Beta(1.5, 1)` or `LN(m=1.5, s=1)`.
    pub fn label(&self) -> String {
        match *self {
            Self::Beta { alpha, beta, .. } => format!("Beta({alpha}, {beta})"),
            Self::LogitNormal { m, s } => format!("LN(m={m}, s={s})"),
            Self::Uniform => "Uniform(0, 1)".to_string(),
            Self::LnBeta(mix) => {
                let [(wl, ln), (wb, beta)] = mix.parts();
                format!("{wl} {} + {wb} {}", ln.label(), beta.label())
            }
        }
    }

    /// Draw one tau.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        match *self {
            Self::Beta {
                alpha,
                beta,
                scale,
                offset,
            } => {
                // Parameters were validated, so the distribution exists.
                let d = rand_distr::Beta::new(alpha, beta).expect("validated beta parameters");
                d.sample(rng) * scale + offset
            }
            Self::LogitNormal { m, s } => {
                let z: f64 = StandardNormal.sample(rng);
                sigmoid(s * z - m)
            }
            Self::Uniform => rng.random::<f64>(),
            Self::LnBeta(mix) => {
                let [(_, ln), (_, beta)] = mix.parts();
                if rng.random::<f64>() < mix.share {
                    beta.sample(rng)
                } else {
                    ln.sample(rng)
                }
            }
        }
    }

    /// Density of tau at `x`.
    pub fn pdf(&self, x: f64) -> f64 {
        match *self {
            Self::Beta {
                alpha,
                beta,
                scale,
                offset,
            } => {
                let u = (x - offset) / scale;
                if u <= 0.0 || u >= 1.0 {
                    return 0.0;
                }
                let ln_b = ln_gamma(alpha) + ln_gamma(beta) - ln_gamma(alpha + beta);
                ((alpha - 1.0) * u.ln() + (beta - 1.0) * (1.0 - u).ln() - ln_b).exp() / scale
            }
            Self::LogitNormal { m, s } => {
                if x <= 0.0 || x >= 1.0 {
                    return 0.0;
                }
                let z = (logit(x) + m) / s;
                (-0.5 * z * z).exp() / (s * (2.0 * std::f64::consts::PI).sqrt()) / (x * (1.0 - x))
            }
            Self::Uniform => {
                if (0.0..=1.0).contains(&x) {
                    1.0
                } else {
                    0.0
                }
            }
            Self::LnBeta(mix) => mix.mix(|p| p.pdf(x)),
        }
    }

    /// P(tau < x), exact.
    pub fn cdf(&self, x: f64) -> f64 {
        match *self {
            Self::Beta {
                alpha,
                beta,
                scale,
                offset,
            } => {
                let u = (x - offset) / scale;
                if u <= 0.0 {
                    0.0
                } else if u >= 1.0 {
                    1.0
                } else {
                    regularized_incomplete_beta(alpha, beta, u)
                }
            }
            Self::LogitNormal { m, s } => {
                if x <= 0.0 {
                    0.0
                } else if x >= 1.0 {
                    1.0
                } else {
                    normal_cdf((logit(x) + m) / s)
                }
            }
            Self::Uniform => x.clamp(0.0, 1.0),
            Self::LnBeta(mix) => mix.mix(|p| p.cdf(x)),
        }
    }

    /// E[tau]: closed form for Beta and Uniform, quadrature in logit space for the Logit-Normal
    /// (accurate to about 1e-10).
    pub fn mean(&self) -> f64 {
        match *self {
            Self::Beta {
                alpha,
                beta,
                scale,
                offset,
            } => offset + scale * alpha / (alpha + beta),
            Self::LogitNormal { m, s } => {
                // E[sigmoid(s z - m)] with z ~ N(0,1): Simpson over z in [-12, 12].
                let n = 4000;
                let (a, b) = (-12.0f64, 12.0f64);
                let h = (b - a) / n as f64;
                let f = |z: f64| {
                    sigmoid(s * z - m) * (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt()
                };
                let mut acc = f(a) + f(b);
                for i in 1..n {
                    let w = if i % 2 == 1 { 4.0 } else { 2.0 };
                    acc += w * f(a + i as f64 * h);
                }
                acc * h / 3.0
            }
            Self::Uniform => 0.5,
            Self::LnBeta(mix) => mix.mix(Self::mean),
        }
    }
}

impl std::str::FromStr for NoiseSchedule {
    type Err = PolicyError;
    /// [`NoiseSchedule::parse`].
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn monte_carlo(s: &NoiseSchedule, n: usize, below: f64) -> (f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (mut hits, mut sum) = (0usize, 0.0);
        for _ in 0..n {
            let t = s.sample(&mut rng);
            assert!((0.0..=1.0).contains(&t), "{} drew {t}", s.label());
            hits += (t < below) as usize;
            sum += t;
        }
        (hits as f64 / n as f64, sum / n as f64)
    }

    #[test]
    fn paper_figures() {
        let beta = NoiseSchedule::pi05();
        let ln = NoiseSchedule::fact();
        let pb = beta.cdf(0.2);
        let pl = ln.cdf(0.2);
        // 8.9 % and 54.5 % and "6.1x" as printed in the paper.
        assert_eq!(format!("{:.1}", pb * 100.0), "8.9");
        assert_eq!(format!("{:.1}", pl * 100.0), "54.5");
        assert_eq!(format!("{:.1}", pl / pb), "6.1");
        // The LN location sweep's values of P(tau < 0.2), computed once with SciPy.
        for (m, want) in [(-1.5, 0.0019), (-0.5, 0.0296), (0.0, 0.0828), (0.5, 0.1877)] {
            let p = NoiseSchedule::LogitNormal { m, s: 1.0 }.cdf(0.2);
            assert!((p - want).abs() < 5e-5, "m={m}: {p} vs {want}");
        }
    }

    #[test]
    fn cdf_and_mean_match_monte_carlo() {
        let n = 200_000;
        for s in [
            NoiseSchedule::pi05(),
            NoiseSchedule::fact(),
            NoiseSchedule::LogitNormal { m: -0.5, s: 0.7 },
            NoiseSchedule::Beta {
                alpha: 2.0,
                beta: 3.0,
                scale: 0.999,
                offset: 0.001,
            },
            NoiseSchedule::Uniform,
            NoiseSchedule::LnBeta(LnBeta::fact(0.3)),
        ] {
            for x in [0.1, 0.2, 0.5, 0.9] {
                let (p, mean) = monte_carlo(&s, n, x);
                // 5 standard errors of a proportion.
                let se = (s.cdf(x) * (1.0 - s.cdf(x)) / n as f64).sqrt();
                assert!(
                    (p - s.cdf(x)).abs() < 5.0 * se + 1e-9,
                    "{} cdf({x}) {} vs MC {p}",
                    s.label(),
                    s.cdf(x)
                );
                assert!((mean - s.mean()).abs() < 3e-3, "{} mean", s.label());
            }
        }
    }

    #[test]
    fn pdf_integrates_to_cdf() {
        for s in [
            NoiseSchedule::pi05(),
            NoiseSchedule::fact(),
            NoiseSchedule::Uniform,
            NoiseSchedule::LnBeta(LnBeta::fact(0.3)),
        ] {
            // Midpoint rule from 0 to 0.6.
            let n = 200_000;
            let h = 0.6 / n as f64;
            let integral: f64 = (0..n).map(|i| s.pdf((i as f64 + 0.5) * h) * h).sum();
            assert!(
                (integral - s.cdf(0.6)).abs() < 1e-4,
                "{}: {integral} vs {}",
                s.label(),
                s.cdf(0.6)
            );
        }
    }

    #[test]
    fn mixture_reads_from_a_config_table() {
        let text = "kind = \"ln_beta\"\nshare = 0.3\nm = 1.5\ns = 1.0\n";
        let s: NoiseSchedule = toml::from_str(text).unwrap();
        assert_eq!(s, NoiseSchedule::LnBeta(LnBeta::fact(0.3)));
        let back: NoiseSchedule = toml::from_str(&toml::to_string(&s).unwrap()).unwrap();
        assert_eq!(back, s);
        let err = toml::from_str::<NoiseSchedule>(
            "kind = \"ln_beta\"\nshare = 0.3\nm = 1.5\ns = 1.0\nwidth = 2\n",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("width"), "{err}");
    }

    #[test]
    fn same_seed_same_draws() {
        let s = NoiseSchedule::fact();
        let a: Vec<f64> = {
            let mut r = ChaCha8Rng::seed_from_u64(3);
            (0..10).map(|_| s.sample(&mut r)).collect()
        };
        let b: Vec<f64> = {
            let mut r = ChaCha8Rng::seed_from_u64(3);
            (0..10).map(|_| s.sample(&mut r)).collect()
        };
        assert_eq!(a, b);
    }

    #[test]
    fn parse_and_validate() {
        assert_eq!(NoiseSchedule::parse("beta").unwrap(), NoiseSchedule::pi05());
        assert_eq!(
            NoiseSchedule::parse("ln:0.5").unwrap(),
            NoiseSchedule::LogitNormal { m: 0.5, s: 1.0 }
        );
        assert!(
            NoiseSchedule::parse("ln:1,-1")
                .unwrap_err()
                .to_string()
                .contains("schedule.s")
        );
        assert!(
            NoiseSchedule::parse("gamma")
                .unwrap_err()
                .to_string()
                .contains("gamma")
        );
        let mix = NoiseSchedule::parse("ln+beta:0.3").unwrap();
        assert_eq!(mix, NoiseSchedule::LnBeta(LnBeta::fact(0.3)));
        // The mass below 0.2 is the parts' weighted: 0.7 * 54.5 % + 0.3 * 8.9 %.
        let want = 0.7 * NoiseSchedule::fact().cdf(0.2) + 0.3 * NoiseSchedule::pi05().cdf(0.2);
        assert!((mix.cdf(0.2) - want).abs() < 1e-12);
        assert_eq!(
            NoiseSchedule::parse("ln+beta:0.2,1,0.5").unwrap(),
            NoiseSchedule::LnBeta(LnBeta {
                m: 1.0,
                s: 0.5,
                ..LnBeta::fact(0.2)
            })
        );
        assert!(
            NoiseSchedule::parse("ln+beta:1.5")
                .unwrap_err()
                .to_string()
                .contains("schedule.share must be in [0, 1], got 1.5")
        );
        assert!(NoiseSchedule::parse("ln+beta").is_err());
        assert_eq!(
            "ln:2".parse::<NoiseSchedule>().unwrap(),
            NoiseSchedule::LogitNormal { m: 2.0, s: 1.0 }
        );
    }
}
