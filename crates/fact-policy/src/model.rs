//! The joint pi0-style transformer: per layer, prefix tokens use the backbone's weights and
//! suffix tokens the action expert's, and one attention runs over both under a block mask
//! (prefix tokens see the prefix; extra suffix tokens see the prefix and each other; pi0's
//! state token sees the prefix, the extras and itself; action tokens see everything).
//!
//! The suffix is `[context tokens] [action tokens]`: the context (FACT's force-history tokens
//! and pi0's state token) never sees the actions and its expert norms take no time condition
//! (adaptive norms apply only their learned bias to it), so it is independent of the flow
//! time. The sampler therefore runs prefix and context once per observation and caches their
//! keys and values; each Euler step runs only the horizon action tokens. That is what keeps
//! FACT's 30 history tokens from multiplying the cost of every denoising step.
//!
//! Papers: pi0 (arXiv 2410.24164), pi0.5 (arXiv 2504.16054); FACT (this repository's paper),
//! whose force injection plugs in through [`ForceConditioning`].

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use fact_nn::{Init, Linear, RowModulation};

use crate::backbone::{Backbone, Prefix};
use crate::config::{BackboneKind, PolicyConfig};
use crate::expert::Expert;
use crate::force::{ForceConditioning, ForceModule};
use crate::input::PolicyInput;
use crate::layer::{
    AttnGroup, Blocks, Extras, LayerCall, LayerWeights, Stream, joint_layer, suffix_blocks,
};

/// The policy network: backbone and action expert.
#[derive(Module, Debug)]
pub struct PolicyModel {
    /// The configuration the model was built from.
    #[module(skip)]
    pub config: PolicyConfig,
    /// Prefix side.
    pub backbone: Backbone,
    /// Suffix side.
    pub expert: Expert,
    /// Force encoder (none for the plain policy).
    pub force: Option<ForceModule>,
    /// Localisation co-training head ([`PolicyConfig::localise_head`]).
    pub localise: Option<Linear>,
}

/// What the auxiliary heads read from one training forward pass, beside the velocity.
#[derive(Debug, Clone, Default)]
pub struct Heads {
    /// The localisation head's prediction `(batch, 3)` ([`PolicyConfig::localise_head`]).
    pub localised: Option<Tensor<2>>,
    /// The action chunk read from the force tokens alone `(batch, horizon * action_dim)`
    /// ([`FactConfig::predict_actions`](crate::force::FactConfig::predict_actions)).
    pub force_actions: Option<Tensor<2>>,
}

/// Biases of the cache pass and of the steps after it (see [`PolicyModel::cache_biases`]).
pub(crate) struct CacheBiases {
    pub prefix: Tensor<4>,
    pub extras: Option<Tensor<4>>,
    pub state: Option<Tensor<4>>,
    /// The action tokens over the cache and themselves, `(batch, 1, horizon, cache +
    /// horizon)`.
    pub actions: Tensor<4>,
}

impl PolicyModel {
    /// Build a model from a config, every weight drawn from `seed`.
    pub fn new(config: &PolicyConfig, seed: u64, device: &Device) -> Self {
        let mut init = Init::new(seed, device);
        // The config names the backbone; each kind is an implementation of `Prefix`.
        let backbone = match config.backbone.kind {
            BackboneKind::Cnn => Backbone::new(&mut init, config),
        };
        let expert = Expert::new(&mut init, config);
        let force = ForceModule::new(&mut init, &config.force, &config.force_dims());
        // Drawn last, so that every other weight is the same with and without it.
        let localise = config
            .localise_head
            .then(|| Linear::new(&mut init, config.backbone.width, 3, true));
        Self {
            config: config.clone(),
            backbone,
            expert,
            force,
            localise,
        }
    }

    /// Parameter counts per module, computed from the config alone (no weights allocated), so
    /// it works for `pi05_base`'s billions.
    pub fn param_counts(c: &PolicyConfig) -> Vec<(&'static str, usize)> {
        let mut v = Backbone::counts(c);
        v.extend(Expert::counts(c));
        v.extend(ForceModule::counts(&c.force, &c.force_dims()));
        if c.localise_head {
            v.push(("localise", c.backbone.width * 3 + 3));
        }
        v
    }

    /// The force conditioning of a batch: the encoder's when the model has one and the input
    /// carries F/T, else whatever the input brings.
    pub fn conditioning(&self, input: &PolicyInput) -> ForceConditioning {
        match (&self.force, &input.wrench) {
            (Some(enc), Some(w)) => enc.encoder().encode(&self.config.force_dims(), w),
            _ => input.force.clone(),
        }
    }

    /// The batch's [`Blocks`] with `extra` extra tokens.
    fn blocks(&self, input: &PolicyInput, extra: usize) -> Blocks {
        let c = &self.config;
        let state = usize::from(!c.variant.state_in_prefix());
        Blocks::new(
            input.batch,
            &self.backbone.mask(c, input),
            &suffix_blocks(extra, state, c.horizon),
        )
    }

    /// Number of context tokens (extras and pi0's state) before the action tokens.
    pub fn context_len(&self, force: &ForceConditioning) -> usize {
        force.extra_len() + usize::from(!self.config.variant.state_in_prefix())
    }

    /// The velocity field without a cache: one joint attention per layer over prefix and
    /// suffix, as in training. `noisy`: `(batch, horizon, action_dim)`; `tau`: `batch` times.
    /// Returns `(batch, horizon, action_dim)`.
    pub fn forward(&self, input: &PolicyInput, noisy: Tensor<3>, tau: &[f32]) -> Tensor<3> {
        self.forward_with_heads(input, noisy, tau).0
    }

    /// [`PolicyModel::forward`], and what the auxiliary heads the model has read
    /// ([`Heads`]): the localisation head from the mean over the image tokens of the
    /// prefix's hidden states as the last layer reads them (after every layer for ForceVLA),
    /// FACT's action head from its force tokens.
    pub fn forward_with_heads(
        &self,
        input: &PolicyInput,
        noisy: Tensor<3>,
        tau: &[f32],
    ) -> (Tensor<3>, Heads) {
        let c = &self.config;
        let device = noisy.device();
        let force = self.conditioning(input);
        let extra = force.extra_len();
        let n_ctx = self.context_len(&force);
        let dg = force.delta_gamma.as_ref();
        let len = c.prefix_len() + c.suffix_len(extra);
        let keys: Vec<usize> = (0..len).collect();
        let joint = self.blocks(input, extra).bias(0..len, &keys, &device);
        let mut p = self.backbone.embed(c, input);
        let emb = self.expert.embed_actions(c, noisy, tau);
        let ctx = self
            .expert
            .embed_context(c, &input.state, force.extra_tokens.as_ref());
        let hz = c.horizon;
        let mut s = match ctx {
            Some(ctx) => Tensor::cat(vec![ctx, emb.tokens], 1),
            None => emb.tokens,
        };
        let cond = emb.cond.as_ref();
        let last = if self.reads_prefix_output() {
            c.attention.layers
        } else {
            c.attention.layers - 1
        };
        let everything = [AttnGroup::all(len, len, &joint)];
        for (l, el) in self.expert.layers.iter().enumerate() {
            // The weights as views of this step's parameters: autodiff reaches them through it.
            let wp = self.backbone.layer_weights(l);
            let ws = LayerWeights::new(&el.attn, &el.mlp);
            let (pre, post) = self.backbone.layer_norms(l);
            let out = joint_layer(
                &c.attention,
                LayerCall {
                    prefix: Some(Stream {
                        x: p.clone(),
                        weights: &wp,
                        pre: RowModulation::all(pre),
                        post: RowModulation::all(post),
                        rope: None,
                    }),
                    suffix: Some(Stream {
                        x: s,
                        weights: &ws,
                        pre: el.pre_norm.rows(n_ctx, hz, cond, dg),
                        post: el.post_norm.rows(n_ctx, hz, cond, dg),
                        rope: None,
                    }),
                    past: None,
                    groups: &everything,
                    extras: Extras::Leading {
                        n: extra,
                        gates: force.layer_gates(l),
                    },
                    actions: hz,
                    // The prefix output of the last layer feeds nothing (but ForceVLA).
                    prefix_out: l < last,
                    fused: false,
                },
            );
            s = out.suffix.expect("the suffix was carried");
            if let Some(next) = out.prefix {
                p = next;
            }
        }
        let localised = self.localise.as_ref().map(|head| {
            let images = self.backbone.image_positions(c);
            let [b, _, d] = p.dims();
            head.forward(
                p.clone()
                    .narrow(1, images.start, images.len())
                    .mean_dim(1)
                    .reshape([b, d]),
            )
        });
        let offset = self.action_offset(input, p);
        let heads = Heads {
            localised,
            force_actions: self
                .force
                .as_ref()
                .and_then(|f| f.predicted_actions(&force)),
        };
        (self.expert.head(c, s, cond, dg, offset.as_ref()), heads)
    }

    /// Whether the force method reads the final prefix output (ForceVLA), so the last
    /// backbone layer runs in full.
    pub(crate) fn reads_prefix_output(&self) -> bool {
        self.config
            .force
            .method
            .spec()
            .is_some_and(|m| m.reads_prefix_output())
    }

    /// ForceVLA's offset from the final prefix output (None for every other method).
    pub(crate) fn action_offset(
        &self,
        input: &PolicyInput,
        prefix: Tensor<3>,
    ) -> Option<Tensor<3>> {
        match (&self.force, &input.wrench) {
            (Some(f), Some(w)) => f
                .encoder()
                .action_offset(&self.config.force_dims(), prefix, w),
            _ => None,
        }
    }

    /// Attention biases of the cache pass: prefix queries over the prefix
    /// `(batch, 1, prefix, prefix)`; extra tokens over prefix and extras; pi0's state token
    /// over prefix and itself (each group attends only the keys it may see, so that adding
    /// extras leaves the state token's arithmetic exactly as in the base model); and the
    /// steps' action tokens over the cache and themselves (the cache holds the prefix and
    /// pi0's state token, not the extras: see `layer::Extras`).
    pub(crate) fn cache_biases(
        &self,
        input: &PolicyInput,
        force: &ForceConditioning,
        device: &Device,
    ) -> CacheBiases {
        let extra = force.extra_len();
        let n_ctx = self.context_len(force);
        let lp = self.config.prefix_len();
        let ls = self.config.suffix_len(extra);
        let blocks = self.blocks(input, extra);
        let prefix: Vec<usize> = (0..lp).collect();
        let with_extras: Vec<usize> = (0..lp + extra).collect();
        let with_state: Vec<usize> = (0..lp).chain(lp + extra..lp + n_ctx).collect();
        let cached: Vec<usize> = (0..lp).chain(lp + extra..lp + ls).collect();
        CacheBiases {
            prefix: blocks.bias(0..lp, &prefix, device),
            extras: (extra > 0).then(|| blocks.bias(lp..lp + extra, &with_extras, device)),
            state: (n_ctx > extra)
                .then(|| blocks.bias(lp + extra..lp + n_ctx, &with_state, device)),
            actions: blocks.bias(lp + ls - self.config.horizon..lp + ls, &cached, device),
        }
    }

    /// A dummy input of the right shapes, for shape tests and benchmarks: grey images, a
    /// fixed instruction, zero state, and `extra` random extra suffix tokens.
    pub fn fake_input(&self, batch: usize, extra: usize, device: &Device) -> PolicyInput {
        let c = &self.config;
        let s = c.vision.image_size;
        let images = Tensor::<4>::zeros([batch * c.vision.cameras, 3, s, s], device);
        let tok = crate::tokenizer::Tokenizer::new(c.language.vocab_size, c.language.max_tokens)
            .encode("insert the plug into the socket");
        let mut ids = Vec::new();
        let mut valid = Vec::new();
        for _ in 0..batch {
            ids.extend(tok.ids.iter().map(|&i| i as i64));
            valid.extend(tok.valid.iter().copied());
        }
        let text = Tensor::<2, Int>::from_data(
            TensorData::new(ids, [batch, c.language.max_tokens]),
            device,
        );
        let state = Tensor::<2>::zeros([batch, c.state_dim], device);
        let extra_tokens = (extra > 0).then(|| {
            let n = batch * extra * c.expert.width;
            let v: Vec<f32> = (0..n)
                .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
                .collect();
            Tensor::<3>::from_data(TensorData::new(v, [batch, extra, c.expert.width]), device)
        });
        PolicyInput {
            batch,
            images,
            text,
            text_valid: valid,
            state,
            force: ForceConditioning {
                extra_tokens,
                delta_gamma: None,
                extra_gates: None,
            },
            wrench: None,
        }
    }
}
