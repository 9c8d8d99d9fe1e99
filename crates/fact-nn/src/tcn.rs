use burn::module::{Module, Param};
use burn::tensor::activation::relu;
use burn::tensor::module::linear;
use burn::tensor::{Int, Tensor, TensorData};

use crate::Init;

/// One residual block of a causal temporal convolutional network (Bai et al. 2018):
/// two dilated causal convolutions (left padding only, so output t sees inputs <= t), ReLU,
/// and a 1x1 projection on the skip path when the width changes.
#[derive(Module, Debug)]
pub struct TcnBlock {
    /// `(out, in, kernel)`.
    pub conv1_w: Param<Tensor<3>>,
    /// `(out)`.
    pub conv1_b: Param<Tensor<1>>,
    /// `(out, out, kernel)`.
    pub conv2_w: Param<Tensor<3>>,
    /// `(out)`.
    pub conv2_b: Param<Tensor<1>>,
    /// `(out, in, 1)` when in != out.
    pub skip_w: Option<Param<Tensor<3>>>,
    /// Dilation of both convolutions.
    pub dilation: usize,
    /// Kernel size.
    pub kernel: usize,
}

impl TcnBlock {
    /// A block from `c_in` to `c_out` channels.
    pub fn new(init: &mut Init, c_in: usize, c_out: usize, kernel: usize, dilation: usize) -> Self {
        let b1 = 1.0 / ((c_in * kernel) as f32).sqrt();
        let b2 = 1.0 / ((c_out * kernel) as f32).sqrt();
        Self {
            conv1_w: init.uniform([c_out, c_in, kernel], b1),
            conv1_b: init.uniform([c_out], b1),
            conv2_w: init.uniform([c_out, c_out, kernel], b2),
            conv2_b: init.uniform([c_out], b2),
            skip_w: (c_in != c_out)
                .then(|| init.uniform([c_out, c_in, 1], 1.0 / (c_in as f32).sqrt())),
            dilation,
            kernel,
        }
    }

    /// Parameter count, without building it.
    pub fn count(c_in: usize, c_out: usize, kernel: usize) -> usize {
        c_out * c_in * kernel
            + c_out
            + c_out * c_out * kernel
            + c_out
            + if c_in != c_out { c_out * c_in } else { 0 }
    }

    /// The weights as [`TcnBlock::causal`]'s matmul takes them: each convolution's
    /// `(out, in, k)` permuted to `(k * in, out)` (row `j * in + c` holds `W[:, c, j]`), the
    /// skip projection as `(out, in)`. The training path builds them at every call (autodiff
    /// goes through the permute); inference builds them once with [`CausalTcn::prepare`].
    fn weights(&self) -> BlockWeights {
        let unfold = |w: &Param<Tensor<3>>| {
            let [c_out, c_in, k] = w.shape().dims::<3>();
            w.val().permute([2, 1, 0]).reshape([k * c_in, c_out])
        };
        BlockWeights {
            conv1: unfold(&self.conv1_w),
            conv1_b: self.conv1_b.val(),
            conv2: unfold(&self.conv2_w),
            conv2_b: self.conv2_b.val(),
            skip: self.skip_w.as_ref().map(|w| {
                let [c_out, c_in, _] = w.shape().dims::<3>();
                w.val().reshape([c_out, c_in])
            }),
        }
    }

    /// A dilated causal convolution in channels-last layout, as one matmul: the `kernel`
    /// time-shifted copies of the (left-padded) input are concatenated on the channel axis
    /// and multiplied by the unfolded `(kernel * in, out)` weight. burn-flex's direct conv1d
    /// took about 5 ms for FACT's 30 windows; this form is a few gemm calls.
    /// `x`: `(n, t, in)` -> `(n, t, out)`.
    fn causal(&self, x: Tensor<3>, weight: Tensor<2>, bias: Tensor<1>) -> Tensor<3> {
        let [n, t, c_in] = x.dims();
        let pad = (self.kernel - 1) * self.dilation;
        let padded = if pad > 0 {
            Tensor::cat(vec![Tensor::zeros([n, pad, c_in], &x.device()), x], 1)
        } else {
            x
        };
        let taps: Vec<Tensor<3>> = (0..self.kernel)
            .map(|j| padded.clone().narrow(1, j * self.dilation, t))
            .collect();
        linear(Tensor::cat(taps, 2), weight, Some(bias))
    }

    fn forward_with(&self, x: Tensor<3>, w: BlockWeights) -> Tensor<3> {
        let h = relu(self.causal(x.clone(), w.conv1, w.conv1_b));
        let h = relu(self.causal(h, w.conv2, w.conv2_b));
        let skip = match w.skip {
            Some(s) => x.matmul(s.transpose().unsqueeze()),
            None => x,
        };
        relu(h + skip)
    }

    /// `x`: `(n, t, c_in)` -> `(n, t, c_out)`, channels last.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_with(x, self.weights())
    }

    /// The block's outputs at positions `plan.out` only, from its input `x` at positions
    /// `plan.input`, both time-major (`(plan.input.len(), n, c_in)` -> `(plan.out.len(), n,
    /// c_out)`): the same sums as [`TcnBlock::forward`] at those positions, without computing
    /// the others. Time-major, every row a tap reads is one contiguous `n * c` slab.
    fn forward_at(&self, x: Tensor<3>, w: BlockWeights, plan: &BlockPlan) -> Tensor<3> {
        let [_, n, c_in] = x.dims();
        // One zero row stands for the causal padding.
        let x = Tensor::cat(vec![x.clone(), Tensor::zeros([1, n, c_in], &x.device())], 0);
        let h = relu(self.gathered(x.clone(), &plan.input, &plan.mid, w.conv1, w.conv1_b));
        let [_, _, c_mid] = h.dims();
        let h = Tensor::cat(
            vec![h.clone(), Tensor::zeros([1, n, c_mid], &h.device())],
            0,
        );
        let h = relu(self.gathered(h, &plan.mid, &plan.out, w.conv2, w.conv2_b));
        let at_out = select_steps(x, &index_of(&plan.input, &plan.out, 0));
        let skip = match w.skip {
            Some(s) => at_out.matmul(s.transpose().unsqueeze()),
            None => at_out,
        };
        relu(h + skip)
    }

    /// A causal convolution's outputs at `out` from a time-major input known at `have` (plus
    /// a last zero row for the padding).
    fn gathered(
        &self,
        x: Tensor<3>,
        have: &[usize],
        out: &[usize],
        weight: Tensor<2>,
        bias: Tensor<1>,
    ) -> Tensor<3> {
        let taps: Vec<Tensor<3>> = (0..self.kernel)
            .map(|j| {
                let shift = (self.kernel - 1 - j) * self.dilation;
                select_steps(x.clone(), &index_of(have, out, shift))
            })
            .collect();
        linear(Tensor::cat(taps, 2), weight, Some(bias))
    }
}

/// Which positions one block reads and computes for a [`CausalTcn::forward_last`].
#[derive(Debug, Clone)]
struct BlockPlan {
    input: Vec<usize>,
    mid: Vec<usize>,
    out: Vec<usize>,
}

/// The positions a convolution's outputs at `out` read (earlier than 0 is the padding).
fn reads(out: &[usize], kernel: usize, dilation: usize) -> Vec<usize> {
    let mut v: Vec<usize> = out
        .iter()
        .flat_map(|&p| (0..kernel).filter_map(move |j| p.checked_sub(j * dilation)))
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Backwards from the last of `t` outputs: what each block (kernel `kernel`, dilation 2^i for
/// block i of `blocks`) must read and compute, first block first.
fn last_step_plans(kernel: usize, blocks: usize, t: usize) -> Vec<BlockPlan> {
    let mut plans = Vec::with_capacity(blocks);
    let mut out = vec![t - 1];
    for i in (0..blocks).rev() {
        let mid = reads(&out, kernel, 1 << i);
        let mut input = reads(&mid, kernel, 1 << i);
        input.extend_from_slice(&out);
        input.sort_unstable();
        input.dedup();
        plans.push(BlockPlan {
            input: input.clone(),
            mid,
            out,
        });
        out = input;
    }
    plans.reverse();
    plans
}

/// For each `p - shift` (`p` in `want`), its row in `have`, or `have.len()` (the zero row)
/// before the start.
fn index_of(have: &[usize], want: &[usize], shift: usize) -> Vec<i64> {
    want.iter()
        .map(|&p| match p.checked_sub(shift) {
            Some(q) => have.binary_search(&q).expect("planned position") as i64,
            None => have.len() as i64,
        })
        .collect()
}

/// Steps `idx` of a time-major `x` (`(t, n, c)` -> `(idx.len(), n, c)`).
///
/// The select runs on the 2-D view `(t, n * c)`: burn-flex's `select_add` (the select's
/// backward) adds whole rows of a 2-D tensor but computes every element's coordinates of a
/// 3-D one, which made a select on the time axis of `(n, t, c)` an eighth of FACT's training
/// time (perf).
fn select_steps(x: Tensor<3>, idx: &[i64]) -> Tensor<3> {
    let [t, n, c] = x.dims();
    if idx.len() == t && idx.iter().enumerate().all(|(i, &v)| v == i as i64) {
        return x;
    }
    let k = idx.len();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(idx.to_vec(), [k]), &x.device());
    x.reshape([t, n * c]).select(0, idx).reshape([k, n, c])
}

/// One block's weights laid out for the matmul form (see [`TcnBlock::causal`]).
#[derive(Debug, Clone)]
struct BlockWeights {
    conv1: Tensor<2>,
    conv1_b: Tensor<1>,
    conv2: Tensor<2>,
    conv2_b: Tensor<1>,
    skip: Option<Tensor<2>>,
}

/// A [`CausalTcn`]'s weights laid out once for inference ([`CausalTcn::prepare`]): the
/// per-call weight permutes cost more than the convolutions of one F/T window. A copy: later
/// changes to the network are not seen.
#[derive(Debug, Clone)]
pub struct PreparedTcn {
    blocks: Vec<BlockWeights>,
}

/// A stack of [`TcnBlock`]s with dilations 1, 2, 4, ... (FACT: 4 blocks, kernel 3, hidden 64).
#[derive(Module, Debug)]
pub struct CausalTcn {
    /// The blocks, dilation doubling each.
    pub blocks: Vec<TcnBlock>,
}

impl CausalTcn {
    /// `blocks` blocks from `c_in` channels to `hidden`.
    pub fn new(init: &mut Init, c_in: usize, hidden: usize, blocks: usize, kernel: usize) -> Self {
        let blocks = (0..blocks)
            .map(|i| {
                TcnBlock::new(
                    init,
                    if i == 0 { c_in } else { hidden },
                    hidden,
                    kernel,
                    1 << i,
                )
            })
            .collect();
        Self { blocks }
    }

    /// Parameter count, without building it.
    pub fn count(c_in: usize, hidden: usize, blocks: usize, kernel: usize) -> usize {
        (0..blocks)
            .map(|i| TcnBlock::count(if i == 0 { c_in } else { hidden }, hidden, kernel))
            .sum()
    }

    /// Multiply-adds of [`CausalTcn::forward_last`] on one `t`-step window: the convolution
    /// steps its plan computes (the causal padding's taps included, as the kernel multiplies
    /// them) and the skip projection where the width changes. [`CausalTcn::forward`] over the
    /// whole window costs `t` convolution steps per layer instead.
    pub fn last_step_macs(
        c_in: usize,
        hidden: usize,
        blocks: usize,
        kernel: usize,
        t: usize,
    ) -> u64 {
        last_step_plans(kernel, blocks, t)
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let cin = if i == 0 { c_in } else { hidden };
                let skip = if cin != hidden { cin * hidden } else { 0 };
                (p.mid.len() * kernel * cin * hidden
                    + p.out.len() * (kernel * hidden * hidden + skip)) as u64
            })
            .sum()
    }

    /// `x`: `(n, t, c_in)` -> `(n, t, hidden)` (channels last); output step t depends on
    /// inputs 0..=t only.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.blocks.iter().fold(x, |h, b| b.forward(h))
    }

    /// The weights laid out for [`CausalTcn::forward_prepared`] (inference).
    pub fn prepare(&self) -> PreparedTcn {
        PreparedTcn {
            blocks: self.blocks.iter().map(TcnBlock::weights).collect(),
        }
    }

    /// [`CausalTcn::forward`] with weights from [`CausalTcn::prepare`]: the same operations on
    /// the same values, so the same output bit for bit, without the weight permutes.
    pub fn forward_prepared(&self, prepared: &PreparedTcn, x: Tensor<3>) -> Tensor<3> {
        self.blocks
            .iter()
            .zip(&prepared.blocks)
            .fold(x, |h, (b, w)| b.forward_with(h, w.clone()))
    }

    /// The last step of [`CausalTcn::forward`] alone, `(n, t, c_in)` -> `(n, hidden)`,
    /// computing only the positions it depends on. With FACT's 4 blocks, kernel 3 and
    /// 27-sample windows, that is 50 of the 189 hidden-width convolution steps. Training runs
    /// the TCN on 30 windows per sample; with this path it is about a tenth of FACT's training
    /// time (perf), the 30 history tokens in every expert layer being the larger part.
    pub fn forward_last(&self, x: Tensor<3>) -> Tensor<2> {
        self.last_with(x, self.blocks.iter().map(TcnBlock::weights).collect())
    }

    /// [`CausalTcn::forward_last`] with weights from [`CausalTcn::prepare`].
    pub fn forward_last_prepared(&self, prepared: &PreparedTcn, x: Tensor<3>) -> Tensor<2> {
        self.last_with(x, prepared.blocks.clone())
    }

    fn last_with(&self, x: Tensor<3>, weights: Vec<BlockWeights>) -> Tensor<2> {
        let [n, t, _] = x.dims();
        let kernel = self.blocks.first().map_or(1, |b| b.kernel);
        debug_assert!(
            self.blocks
                .iter()
                .enumerate()
                .all(|(i, b)| b.kernel == kernel && b.dilation == 1 << i)
        );
        let plans = last_step_plans(kernel, self.blocks.len(), t);
        // Time-major from here (see `forward_at`); the first block's input is the whole
        // window: keep the rows it reads.
        let x = select_steps(
            x.swap_dims(0, 1),
            &index_of(&(0..t).collect::<Vec<_>>(), &plans[0].input, 0),
        );
        let y = self
            .blocks
            .iter()
            .zip(weights)
            .zip(&plans)
            .fold(x, |h, ((b, w), plan)| b.forward_at(h, w, plan));
        let hidden = y.dims()[2];
        y.reshape([n, hidden])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_step_costs_what_its_plan_computes() {
        // FACT's TCN: 4 blocks of kernel 3, dilations 1, 2, 4, 8, on 27-sample windows. At a
        // constant width every convolution step costs 3 h^2: the first block's first
        // convolution runs all 27 steps, the other seven 50 of their 189.
        let h = 8;
        assert_eq!(
            CausalTcn::last_step_macs(h, h, 4, 3, 27),
            (27 + 50) * 3 * (h * h) as u64
        );
        // The plans, block by block: the positions of FACT's last step.
        let plans = last_step_plans(3, 4, 27);
        let sizes: Vec<(usize, usize, usize)> = plans
            .iter()
            .map(|p| (p.input.len(), p.mid.len(), p.out.len()))
            .collect();
        assert_eq!(sizes, [(27, 27, 14), (14, 14, 7), (7, 7, 4), (4, 3, 1)]);
        // A one-step window: every block computes its one step, as the whole-window pass.
        let (c_in, k) = (6, 3);
        let one: u64 = (0..4)
            .map(|i| {
                let cin = if i == 0 { c_in } else { h };
                let skip = if cin != h { cin * h } else { 0 };
                (k * cin * h + k * h * h + skip) as u64
            })
            .sum();
        assert_eq!(CausalTcn::last_step_macs(c_in, h, 4, k, 1), one);
    }
}
