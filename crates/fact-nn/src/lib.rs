//! Neural-network blocks of fact, on burn 0.22 (`Tensor<D>`, backend chosen by the device).
//!
//! One block, one place: every model of fact builds on these. Shapes are in each doc comment.
//! Parameters are initialised from an explicit seeded [`Init`], never from a global RNG, so the
//! same seed gives the same bytes.

mod attention;
mod device;
mod error;
mod fused;
mod gate;
mod init;
mod linear;
mod mlp;
mod norm;
pub mod params;
mod rope;
mod tcn;
mod time;

pub use attention::{
    KvCache, LayerKv, attention_bias, fused_sdpa, merge_heads, repeat_kv, sdpa, split_heads,
};
pub use device::{DeviceKind, device, is_flex};
pub use error::NnError;
pub use fused::{
    attention_softmax, attention_softmax_composed, gated_gelu, gated_gelu_composed, rms_modulate,
    rms_modulate_composed,
};
pub use gate::contact_gate;
pub use init::Init;
pub use linear::{Linear, Lora};
pub use mlp::{GatedMlp, gelu_tanh};
pub use norm::{AdaRmsNorm, LayerNorm, Modulation, RmsNorm, RowModulation, rms_normalize};
pub use rope::Rope;
pub use tcn::{CausalTcn, PreparedTcn, TcnBlock};
pub use time::{sincos_embedding, sincos_time_embedding};

/// A tensor's values on the host as `f32`, in row-major order.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 data converts to f32")
}

/// Re-exported so downstream crates name one tensor type.
pub use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
