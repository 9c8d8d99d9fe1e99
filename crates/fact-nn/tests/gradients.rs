//! Finite-difference checks of every block's gradients on the flex autodiff device: the
//! autodiff gradient of `L = sum(out * R)` must match central differences, for the inputs and
//! the parameters. Catches backends whose backward passes are wrong (candle 0.11.1's CPU
//! conv1d, for one, gave wrong gradients when this project compared backends).

use fact_nn::{
    AdaRmsNorm, CausalTcn, Device, GatedMlp, Init, Linear, RmsNorm, Tensor, TensorData,
    attention_bias, attention_softmax, attention_softmax_composed, contact_gate, gated_gelu,
    gated_gelu_composed, rms_modulate, rms_modulate_composed, sdpa, to_vec,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn dev() -> Device {
    Device::flex().autodiff()
}

fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Compare autodiff and central-difference gradients of `f` at `inputs`.
/// `f` gets every input as a flat tensor and reshapes it itself.
fn check(
    name: &str,
    inputs: Vec<Vec<f32>>,
    eps: f32,
    tol: f32,
    f: &dyn Fn(&[Tensor<1>]) -> Tensor<1>,
) {
    let device = dev();
    let tensors: Vec<Tensor<1>> = inputs
        .iter()
        .map(|v| {
            Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), &device).require_grad()
        })
        .collect();
    let loss = f(&tensors);
    let grads = loss.backward();
    let analytic: Vec<Vec<f32>> = tensors
        .iter()
        .map(|t| {
            t.grad(&grads)
                .map(to_vec)
                .unwrap_or_else(|| vec![0.0; t.dims()[0]])
        })
        .collect();
    let eval = |vals: &[Vec<f32>]| -> f64 {
        let ts: Vec<Tensor<1>> = vals
            .iter()
            .map(|v| Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), &Device::flex()))
            .collect();
        to_vec(f(&ts))[0] as f64
    };
    let mut worst = 0.0f32;
    for (i, input) in inputs.iter().enumerate() {
        // Up to 24 coordinates per input, spread over the tensor.
        let stride = (input.len() / 24).max(1);
        for j in (0..input.len()).step_by(stride) {
            let mut plus = inputs.clone();
            plus[i][j] += eps;
            let mut minus = inputs.clone();
            minus[i][j] -= eps;
            let fd = ((eval(&plus) - eval(&minus)) / (2.0 * eps as f64)) as f32;
            let ad = analytic[i][j];
            let err = (fd - ad).abs() / fd.abs().max(ad.abs()).max(1.0);
            worst = worst.max(err);
            assert!(
                err < tol,
                "{name}: input {i} coordinate {j}: autodiff {ad} vs finite difference {fd}"
            );
        }
    }
    assert!(worst.is_finite(), "{name}");
}

/// `sum(out * r)` for a fixed random `r`.
fn project<const D: usize>(out: Tensor<D>, seed: u64) -> Tensor<1> {
    let dims = out.dims();
    let n: usize = dims.iter().product();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r: Tensor<D> = Tensor::from_data(TensorData::new(random(&mut rng, n), dims), &out.device());
    (out * r).sum()
}

#[test]
fn attention_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (b, h, lq, lk, d) = (2, 2, 3, 5, 4);
    // A block mask: query i sees keys 0..=i+2, per sample a different pattern.
    let mut allowed = vec![false; b * lq * lk];
    for s in 0..b {
        for i in 0..lq {
            for j in 0..lk {
                allowed[(s * lq + i) * lk + j] = j <= i + 2 - s;
            }
        }
    }
    let inputs = vec![
        random(&mut rng, b * h * lq * d),
        random(&mut rng, b * h * lk * d),
        random(&mut rng, b * h * lk * d),
    ];
    check("sdpa", inputs, 1e-2, 1e-2, &|t| {
        let device = t[0].device();
        let bias = attention_bias(&allowed, b, lq, lk, &device);
        let q = t[0].clone().reshape([b, h, lq, d]);
        let k = t[1].clone().reshape([b, h, lk, d]);
        let v = t[2].clone().reshape([b, h, lk, d]);
        project(sdpa(q, k, v, Some(&bias)), 2)
    });
}

#[test]
fn adarms_and_rmsnorm_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (b, l, d, c) = (2, 3, 6, 5);
    let inputs = vec![
        random(&mut rng, b * l * d), // x
        random(&mut rng, b * c),     // cond
        random(&mut rng, b * d),     // delta gamma
        random(&mut rng, c * 3 * d), // modulation weight (non-zero so every path is live)
        random(&mut rng, 3 * d),     // modulation bias
        random(&mut rng, d),         // rmsnorm weight
    ];
    check("adarms", inputs, 1e-2, 1e-2, &|t| {
        let device = t[0].device();
        let mut init = Init::new(0, &device);
        let mut norm = AdaRmsNorm::new(&mut init, d, c);
        norm.modulation.weight = burn::module::Param::initialized(
            burn::module::ParamId::new(),
            t[3].clone().reshape([c, 3 * d]),
        );
        norm.modulation.bias = Some(burn::module::Param::initialized(
            burn::module::ParamId::new(),
            t[4].clone(),
        ));
        let mut rms = RmsNorm::new(&mut init, d);
        rms.weight = burn::module::Param::initialized(burn::module::ParamId::new(), t[5].clone());
        let x = t[0].clone().reshape([b, l, d]);
        let cond = t[1].clone().reshape([b, c]);
        let dg = t[2].clone().reshape([b, d]);
        let (y, gate) = norm.forward(x.clone(), &cond, Some(&dg));
        let z = rms.forward(x, Some(&dg));
        project(y * gate + z, 4)
    });
}

#[test]
fn mlp_and_linear_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (b, d, hid) = (3, 4, 8);
    check("mlp", vec![random(&mut rng, b * d)], 1e-2, 1e-2, &|t| {
        let device = t[0].device();
        let mut init = Init::new(9, &device);
        let mlp = GatedMlp::new(&mut init, d, hid);
        let lin = Linear::new(&mut init, d, 2, true);
        let x = t[0].clone().reshape([b, d]);
        project(lin.forward(mlp.forward(x)), 6)
    });
}

#[test]
fn tcn_gradients_and_causality() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (n, c, t_len, hidden) = (3, 6, 27, 8);
    let x = random(&mut rng, n * c * t_len);
    check("tcn", vec![x.clone()], 1e-3, 3e-2, &|t| {
        let device = t[0].device();
        let mut init = Init::new(11, &device);
        let tcn = CausalTcn::new(&mut init, c, hidden, 4, 3);
        project(tcn.forward(t[0].clone().reshape([n, t_len, c])), 8)
    });
    // Causality: changing the last input step changes no earlier output step, and samples do
    // not leak into each other.
    let device = Device::flex();
    let mut init = Init::new(11, &device);
    let tcn = CausalTcn::new(&mut init, c, hidden, 4, 3);
    let run = |v: &Vec<f32>| {
        to_vec(tcn.forward(Tensor::<3>::from_data(
            TensorData::new(v.clone(), [n, t_len, c]),
            &device,
        )))
    };
    let base = run(&x);
    let mut x2 = x.clone();
    for ch in 0..c {
        let sample = 1;
        x2[(sample * t_len + t_len - 1) * c + ch] += 1.0; // last step
    }
    let moved = run(&x2);
    for s in 0..n {
        for h in 0..hidden {
            for step in 0..t_len {
                let i = (s * t_len + step) * hidden + h;
                if s != 1 || step < t_len - 1 {
                    assert_eq!(
                        base[i], moved[i],
                        "sample {s} channel {h} step {step} changed"
                    );
                }
            }
        }
    }
}

#[test]
fn tcn_last_step_alone_equals_the_full_forward_and_has_its_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (n, c, t_len, hidden) = (4, 6, 27, 16);
    let x = random(&mut rng, n * t_len * c);
    let device = Device::flex();
    let mut init = Init::new(5, &device);
    let tcn = CausalTcn::new(&mut init, c, hidden, 4, 3);
    let input = Tensor::<3>::from_data(TensorData::new(x.clone(), [n, t_len, c]), &device);
    let full = to_vec(
        tcn.forward(input.clone())
            .narrow(1, t_len - 1, 1)
            .reshape([n, hidden]),
    );
    let last = to_vec(tcn.forward_last(input.clone()));
    let prepared = to_vec(tcn.forward_last_prepared(&tcn.prepare(), input));
    assert_eq!(last.len(), n * hidden);
    assert!(last.iter().any(|v| *v != 0.0));
    for (i, ((a, b), p)) in full.iter().zip(&last).zip(&prepared).enumerate() {
        assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{i}: {a} vs {b}");
        assert_eq!(b.to_bits(), p.to_bits(), "{i}: prepared differs");
    }
    // Shorter windows than the receptive field, and one step, work too.
    for t in [1, 5] {
        let v = random(&mut rng, 2 * t * c);
        let input = Tensor::<3>::from_data(TensorData::new(v, [2, t, c]), &device);
        let full = to_vec(
            tcn.forward(input.clone())
                .narrow(1, t - 1, 1)
                .reshape([2, hidden]),
        );
        let last = to_vec(tcn.forward_last(input));
        for (a, b) in full.iter().zip(&last) {
            assert!(
                (a - b).abs() <= 1e-5 * a.abs().max(1.0),
                "t = {t}: {a} vs {b}"
            );
        }
    }
    check("tcn last step", vec![x], 1e-3, 3e-2, &|t| {
        let device = t[0].device();
        let mut init = Init::new(5, &device);
        let tcn = CausalTcn::new(&mut init, c, hidden, 4, 3);
        project(tcn.forward_last(t[0].clone().reshape([n, t_len, c])), 3)
    });
}

#[test]
fn prepared_tcn_gives_the_same_bits() {
    let device = Device::flex();
    let mut init = Init::new(3, &device);
    let tcn = CausalTcn::new(&mut init, 6, 16, 4, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let x = Tensor::<3>::from_data(
        TensorData::new(random(&mut rng, 5 * 27 * 6), [5, 27, 6]),
        &device,
    );
    let prepared = tcn.prepare();
    let a = to_vec(tcn.forward(x.clone()));
    let b = to_vec(tcn.forward_prepared(&prepared, x));
    assert_eq!(a.len(), 5 * 27 * 16);
    assert!(a.iter().any(|v| *v != 0.0));
    assert_eq!(
        a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
}

#[test]
fn tcn_block_equals_burns_dilated_causal_conv1d() {
    use burn::tensor::activation::relu;
    use burn::tensor::module::conv1d;
    use burn::tensor::ops::ConvOptions;
    let device = Device::flex();
    let (n, c, t_len, hidden, k, d) = (2, 6, 27, 8, 3, 4);
    let mut init = Init::new(5, &device);
    let block = fact_nn::TcnBlock::new(&mut init, c, hidden, k, d);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let x = Tensor::<3>::from_data(
        TensorData::new(random(&mut rng, n * t_len * c), [n, t_len, c]),
        &device,
    );
    let ours = to_vec(block.forward(x.clone()));
    // Reference in burn's (n, channels, time) layout.
    let xc = x.swap_dims(1, 2);
    let opts = || ConvOptions::new_with_padding([1], [((k - 1) * d, 0)], [d], 1);
    let h = relu(conv1d(
        xc.clone(),
        block.conv1_w.val(),
        Some(block.conv1_b.val()),
        opts(),
    ));
    let h = relu(conv1d(
        h,
        block.conv2_w.val(),
        Some(block.conv2_b.val()),
        opts(),
    ));
    let skip = conv1d(
        xc,
        block.skip_w.as_ref().unwrap().val(),
        None,
        ConvOptions::new([1], [0], [1], 1),
    );
    let reference = to_vec(relu(h + skip).swap_dims(1, 2));
    for (a, b) in ours.iter().zip(&reference) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn gate_passes_values_and_blocks_gradients() {
    let device = dev();
    let x = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], [3, 2]),
        &device,
    )
    .require_grad();
    let y = contact_gate(x.clone(), &[1.0, 0.0, 1.0]);
    assert_eq!(to_vec(y.clone()), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let g = to_vec(y.square().sum().backward().pipe(|g| x.grad(&g).unwrap()));
    assert_eq!(g, vec![2.0, 4.0, 0.0, 0.0, 10.0, 12.0]);
    // And through the finite-difference harness with an all-open gate.
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    check("gate", vec![random(&mut rng, 6)], 1e-2, 1e-2, &|t| {
        project(
            contact_gate(t[0].clone().reshape([3, 2]), &[1.0, 1.0, 1.0]),
            14,
        )
    });
}

trait Pipe: Sized {
    fn pipe<R>(self, f: impl FnOnce(Self) -> R) -> R {
        f(self)
    }
}
impl<T> Pipe for T {}

#[test]
fn fused_gated_gelu_gradients() {
    // The fused kernel's hand-written backward against central differences, with inputs wide
    // enough to reach both branches of the sigmoid and its flat tails.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (b, l, m) = (2, 3, 5);
    let x: Vec<f32> = (0..b * l * 2 * m)
        .map(|_| rng.random_range(-4.0f32..4.0))
        .collect();
    check("gated_gelu", vec![x.clone()], 1e-2, 1e-2, &|t| {
        project(gated_gelu(t[0].clone().reshape([b, l, 2 * m])), 8)
    });
    check("gated_gelu_composed", vec![x], 1e-2, 1e-2, &|t| {
        project(gated_gelu_composed(t[0].clone().reshape([b, l, 2 * m])), 8)
    });
}

#[test]
fn fused_gated_gelu_is_the_composition() {
    // The same function: the fused kernel's exponential is its own (correctly rounded where
    // libm's may be half an ulp off),
    // its derivative by another route; both equal to float rounding.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (b, l, m) = (3, 7, 16);
    let x: Vec<f32> = (0..b * l * 2 * m)
        .map(|_| rng.random_range(-6.0f32..6.0))
        .collect();
    let grads_of = |f: &dyn Fn(Tensor<3>) -> Tensor<3>| {
        let t = Tensor::<3>::from_data(TensorData::new(x.clone(), [b, l, 2 * m]), &dev())
            .require_grad();
        let out = f(t.clone());
        let value = to_vec(out.clone());
        let g = project(out, 10).backward();
        (value, to_vec(t.grad(&g).expect("a gradient")))
    };
    let (fused, d_fused) = grads_of(&|t| gated_gelu(t));
    let (composed, d_composed) = grads_of(&|t| gated_gelu_composed(t));
    for (what, f, c) in [("y", &fused, &composed), ("d x", &d_fused, &d_composed)] {
        for (i, (a, c)) in f.iter().zip(c).enumerate() {
            assert!(
                (a - c).abs() <= 1e-6 * c.abs().max(1.0),
                "{what}[{i}]: fused {a}, composed {c}"
            );
        }
    }
    // Without autodiff too (the sampler's path).
    let plain = |f: &dyn Fn(Tensor<3>) -> Tensor<3>| {
        to_vec(f(Tensor::<3>::from_data(
            TensorData::new(x.clone(), [b, l, 2 * m]),
            &Device::flex(),
        )))
    };
    assert_eq!(plain(&|t| gated_gelu(t)), fused);
    assert_eq!(plain(&|t| gated_gelu_composed(t)), composed);
}

#[test]
fn fused_rms_modulate_gradients() {
    // Scale and shift per sample and shared by the batch (the plain norms' and the context
    // rows' case), against central differences.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (b, l, d) = (2, 3, 6);
    for (sb, hb) in [(b, b), (1, 1), (b, 1)] {
        let inputs = vec![
            random(&mut rng, b * l * d),
            random(&mut rng, sb * d),
            random(&mut rng, hb * d),
        ];
        check(
            &format!("rms_modulate {sb} {hb}"),
            inputs,
            1e-2,
            1e-2,
            &|t| {
                let x = t[0].clone().reshape([b, l, d]);
                let scale = t[1].clone().reshape([sb, 1, d]);
                let shift = t[2].clone().reshape([hb, 1, d]);
                project(rms_modulate(x, scale, shift), 12)
            },
        );
    }
}

#[test]
fn fused_rms_modulate_is_the_composition() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let (b, l, d) = (3, 5, 64);
    for (sb, hb) in [(b, b), (1, 1), (1, b)] {
        let (x, sc, sh) = (
            random(&mut rng, b * l * d),
            random(&mut rng, sb * d),
            random(&mut rng, hb * d),
        );
        let run = |f: &dyn Fn(Tensor<3>, Tensor<3>, Tensor<3>) -> Tensor<3>| {
            let t = |v: &Vec<f32>, s: [usize; 3]| {
                Tensor::<3>::from_data(TensorData::new(v.clone(), s), &dev()).require_grad()
            };
            let (tx, ts, th) = (t(&x, [b, l, d]), t(&sc, [sb, 1, d]), t(&sh, [hb, 1, d]));
            let out = f(tx.clone(), ts.clone(), th.clone());
            let value = to_vec(out.clone());
            let g = project(out, 14).backward();
            let grads: Vec<Vec<f32>> = [&tx, &ts, &th]
                .iter()
                .map(|t| to_vec(t.grad(&g).expect("a gradient")))
                .collect();
            (value, grads)
        };
        let (fused, d_fused) = run(&|x, s, h| rms_modulate(x, s, h));
        let (composed, d_composed) = run(&|x, s, h| rms_modulate_composed(x, s, h));
        let close = |what: &str, a: &[f32], c: &[f32]| {
            assert_eq!(a.len(), c.len(), "{what}");
            for (i, (a, c)) in a.iter().zip(c).enumerate() {
                assert!(
                    (a - c).abs() <= 1e-5 * c.abs().max(1.0),
                    "{what}[{i}] ({sb}, {hb}): fused {a}, composed {c}"
                );
            }
        };
        close("value", &fused, &composed);
        for (k, (a, c)) in d_fused.iter().zip(&d_composed).enumerate() {
            close(["d x", "d scale", "d shift"][k], a, c);
        }
    }
}

#[test]
fn fused_attention_softmax_is_the_composition() {
    // Masks shared by the batch and per sample, and none; against burn's softmax of the scaled,
    // masked scores, values and gradients.
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let (b, h, q, k) = (2, 3, 5, 7);
    let scores = random(&mut rng, b * h * q * k);
    for per_batch in [false, true] {
        let bb = if per_batch { b } else { 1 };
        let allowed: Vec<bool> = (0..bb * q * k).map(|i| i % 3 != 1 || i % k == 0).collect();
        let run = |f: &dyn Fn(Tensor<4>, &Tensor<4>) -> Tensor<4>| {
            let t = Tensor::<4>::from_data(TensorData::new(scores.clone(), [b, h, q, k]), &dev())
                .require_grad();
            let bias = attention_bias(&allowed, bb, q, k, &dev());
            let out = f(t.clone(), &bias);
            let value = to_vec(out.clone());
            let g = project(out, 16).backward();
            (value, to_vec(t.grad(&g).expect("a gradient")))
        };
        let (fused, d_fused) = run(&|s, m| attention_softmax(s, m, 0.37));
        let (composed, d_composed) = run(&|s, m| attention_softmax_composed(s, m, 0.37));
        for (what, f, c) in [
            ("y", &fused, &composed),
            ("d scores", &d_fused, &d_composed),
        ] {
            for (i, (a, c)) in f.iter().zip(c).enumerate() {
                assert!(
                    (a - c).abs() <= 1e-6 * c.abs().max(1.0),
                    "{what}[{i}] (per batch {per_batch}): fused {a}, composed {c}"
                );
            }
        }
        // Masked keys get no weight.
        for (i, y) in fused.iter().enumerate() {
            let (sample, row, key) = (i / (h * q * k), i / k % q, i % k);
            let m = if per_batch { sample * q * k } else { 0 } + row * k + key;
            if !allowed[m] {
                assert!(*y < 1e-30, "masked weight {y} at {i}");
            }
        }
    }
}
