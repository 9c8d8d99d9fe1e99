//! The arithmetic of one sampling call, counted from the config alone: multiply-accumulates
//! (MACs) of every matrix product and attention the sampler runs for one action chunk with
//! the prefix KV cache, batch 1, in a rollout (FACT's window cache encodes one new F/T window
//! per call; with force-to-noise, all 30). Norms, activations, softmax and the image encoder are left out: the first three
//! are a few operations per value, and the image encoder is the same for every method (left
//! out, it makes every method's relative cost larger, not smaller).
//!
//! Wall-clock latency on a shared 2-core machine wanders by tens of percent and a CPU cannot
//! run openpi's widths at all; these counts say what a force method adds at any preset,
//! `pi05_base` included (`fact model info --force all`).

use serde::Serialize;

use crate::config::PolicyConfig;

/// MACs of one sampling call, by part.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SamplingCost {
    /// The backbone over the prefix (image, text and pi0.5's state tokens), once per call.
    pub prefix: u64,
    /// Context tokens (force tokens, pi0's state token) through the expert, once per call.
    pub context: u64,
    /// Every Euler step: the action tokens through the expert and the action head.
    pub steps: u64,
    /// The force encoder itself (FACT's MLP and TCN, TA-VLA's MLP, ForceVLA's LIMoE block).
    pub encoder: u64,
}

impl SamplingCost {
    /// Count the config's sampler.
    pub fn of(c: &PolicyConfig) -> Self {
        let u = |x: usize| x as u64;
        let (heads, kv, hd) = (
            u(c.attention.heads),
            u(c.attention.kv_heads),
            u(c.attention.head_dim),
        );
        let layers = u(c.attention.layers);
        // q, k, v and o projections of one token at width d.
        let proj = |d: u64| d * heads * hd + 2 * d * kv * hd + heads * hd * d;
        let mlp = |d: u64, m: u64| 3 * d * m;
        // Scores and weighted values of `q` queries over `k` keys, all heads.
        let attn = |q: u64, k: u64| 2 * q * k * heads * hd;
        let (db, de) = (u(c.backbone.width), u(c.expert.width));
        let lp = u(c.prefix_len());
        let h = u(c.horizon);
        let state = u64::from(!c.variant.state_in_prefix());
        let spec = c.force.method.spec();
        let extra = u(spec.map_or(0, |m| m.extra_tokens()));
        let forcevla = spec.is_some_and(|m| m.reads_prefix_output());

        // Every backbone layer but the last runs fully; the last only gives the expert its
        // keys and values, unless ForceVLA reads the final prefix output.
        let full = if forcevla { layers } else { layers - 1 };
        let mut prefix = full * (lp * (proj(db) + mlp(db, u(c.backbone.mlp))) + attn(lp, lp));
        if !forcevla {
            prefix += lp * 2 * db * kv * hd;
        }

        // Extras and pi0's state token attend to the prefix and their own group.
        let per_token = proj(de) + mlp(de, u(c.expert.mlp));
        let context = layers
            * ((extra + state) * per_token + attn(extra, lp + extra) + attn(state, lp + state))
            + state * u(c.state_dim) * de;

        // Each step: the action tokens' layers, their attention to prefix, state and each
        // other, their separate attention to the extras, the action projections, and pi0's
        // action-time MLP (the adaptive variants' time modulation is computed once per model).
        let a = u(c.action_dim);
        let time_mlp = if c.variant.adarms() {
            0
        } else {
            h * (2 * de * de + de * de)
        };
        let step = layers * (h * per_token + attn(h, lp + state + h) + attn(h, extra))
            + h * 2 * a * de
            + time_mlp;
        let steps = u(c.sample_steps) * step;

        let encoder = spec.map_or(0, |m| m.encoder_macs(&c.force_dims(), !c.force.noise));
        Self {
            prefix,
            context,
            steps,
            encoder,
        }
    }

    /// All parts.
    pub fn total(&self) -> u64 {
        self.prefix + self.context + self.steps + self.encoder
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::force::{FactConfig, ForceMethod};

    fn fact(f: FactConfig) -> ForceMethod {
        ForceMethod::Fact(f)
    }

    #[test]
    fn counts_one_layer_by_hand() {
        // tiny widths, one layer: the prefix's only layer gives keys and values alone.
        let mut c = PolicyConfig::tiny();
        c.attention.layers = 1;
        let lp = c.prefix_len() as u64;
        let kvw = (c.backbone.width * c.attention.kv_heads * c.attention.head_dim) as u64;
        let plain = SamplingCost::of(&c);
        assert_eq!(plain.prefix, lp * 2 * kvw);
        assert_eq!(plain.encoder, 0);
        let (de, hq, hk) = (
            c.expert.width as u64,
            (c.attention.heads * c.attention.head_dim) as u64,
            (c.attention.kv_heads * c.attention.head_dim) as u64,
        );
        let h = c.horizon as u64;
        let state = u64::from(!c.variant.state_in_prefix());
        let token = 2 * de * hq + 2 * de * hk + 3 * de * c.expert.mlp as u64;
        let step = h * token
            + 2 * h * (lp + state + h) * hq
            + 2 * h * c.action_dim as u64 * de
            + if c.variant.adarms() {
                0
            } else {
                3 * h * de * de
            };
        assert_eq!(plain.steps, c.sample_steps as u64 * step);
    }

    #[test]
    fn what_fact_adds_per_part() {
        let c = PolicyConfig::small();
        let plain = SamplingCost::of(&c);
        // The current reading alone touches no token: only its MLP runs.
        let current = SamplingCost::of(&c.clone().with_force(
            fact(FactConfig {
                history: false,
                ..FactConfig::default()
            }),
            false,
        ));
        assert_eq!(
            (current.prefix, current.context, current.steps),
            (plain.prefix, plain.context, plain.steps)
        );
        let d = c.expert.width as u64;
        assert_eq!(current.encoder, 6 * d + d * d + d * d);
        // The history adds 31 context tokens (30 past windows and the current one) and, at
        // every step and layer, the actions' attention to them.
        assert_eq!(FactConfig::default().tokens(), 31);
        let full = SamplingCost::of(&c.clone().with_force(fact(FactConfig::default()), false));
        let hq = (c.attention.heads * c.attention.head_dim) as u64;
        let extra_attn = 2 * c.horizon as u64 * 31 * hq;
        assert_eq!(
            full.steps - plain.steps,
            (c.sample_steps * c.attention.layers) as u64 * extra_attn
        );
        assert!(full.context > plain.context);
        assert_eq!(full.prefix, plain.prefix);
        // Force-to-noise has no window cache: all 31 windows run through the TCN each call.
        let noise = SamplingCost::of(&c.clone().with_force(fact(FactConfig::default()), true));
        let (cur, hist) = (current.encoder, full.encoder - current.encoder);
        assert_eq!(noise.encoder, cur + 31 * hist);
    }

    #[test]
    fn fact_is_a_percent_at_openpi_widths_and_not_at_small() {
        let share = |c: PolicyConfig| {
            let plain = SamplingCost::of(&c).total() as f64;
            let f = SamplingCost::of(&c.with_force(fact(FactConfig::default()), false));
            f.total() as f64 / plain - 1.0
        };
        let base = share(PolicyConfig::pi05_base());
        let small = share(PolicyConfig::small());
        assert!(base > 0.0 && base < 0.02, "pi05_base: {base}");
        // At `small` the 30 history tokens are about as many as the 41-token prefix.
        assert!(small > 0.10, "small: {small}");
    }
}
