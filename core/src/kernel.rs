//! The fast f32 training kernel: batched forward and backward passes over the whole pattern set.
//!
//! Layers of 10 to 20 units are far too narrow for a general matrix product to pay off (per-call
//! overhead and memory traffic dominate), so patterns are packed once into blocks of
//! [`BLOCK`] patterns, stored feature-major inside each block, and every layer is computed for
//! a whole block with the pattern index in the innermost loop, where it vectorises. The
//! activations of a block stay in a small per-thread workspace, so nothing is allocated per
//! epoch. Threads split the blocks and sum their gradients at the end.
//!
//! [`crate::linalg`] holds the f64 reference this kernel is tested against.

use crate::activation::Activation;
use crate::mlp::{LayerShape, layer_shapes, param_count};

/// Patterns per block: the SIMD lanes of the inner loops.
pub const BLOCK: usize = 32;

/// A pattern set packed for the kernel: inputs feature-major per block, padded to whole blocks.
#[derive(Clone, Debug)]
pub struct PackedPatterns {
    dim: usize,
    len: usize,
    inputs: Vec<f32>,
    targets: Vec<f32>,
    mask: Vec<f32>,
}

impl PackedPatterns {
    /// Packs `len` patterns with `dim` inputs each (`inputs` row-major) and their targets.
    pub fn new(dim: usize, inputs: &[f32], targets: &[f32]) -> Self {
        let len = targets.len();
        assert_eq!(inputs.len(), len * dim, "inputs must be len × dim");
        let blocks = len.div_ceil(BLOCK);
        let mut packed = vec![0.0; blocks * BLOCK * dim];
        let mut t = vec![0.0; blocks * BLOCK];
        let mut mask = vec![0.0; blocks * BLOCK];
        for p in 0..len {
            let (block, lane) = (p / BLOCK, p % BLOCK);
            let base = block * BLOCK * dim;
            for f in 0..dim {
                packed[base + f * BLOCK + lane] = inputs[p * dim + f];
            }
            t[p] = targets[p];
            mask[p] = 1.0;
        }
        Self {
            dim,
            len,
            inputs: packed,
            targets: t,
            mask,
        }
    }

    /// Replaces the targets, keeping the packed inputs (the inputs of a phase never change).
    pub fn set_targets(&mut self, targets: &[f32]) {
        assert_eq!(targets.len(), self.len, "one target per pattern");
        self.targets[..self.len].copy_from_slice(targets);
    }

    /// The number of patterns.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there are no patterns.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Inputs per pattern.
    pub fn dim(&self) -> usize {
        self.dim
    }

    fn blocks(&self) -> usize {
        self.len.div_ceil(BLOCK)
    }

    fn block_inputs(&self, block: usize) -> &[f32] {
        let size = BLOCK * self.dim;
        &self.inputs[block * size..(block + 1) * size]
    }
}

/// Per-thread buffers: the activations of every layer for one block, and a gradient accumulator.
#[derive(Clone, Debug)]
struct Workspace {
    /// `outputs[l]` holds layer l's activations, unit-major (`units × BLOCK`).
    outputs: Vec<Vec<f32>>,
    /// Back-propagated deltas for the current and the previous layer.
    delta: Vec<f32>,
    delta_prev: Vec<f32>,
    grad: Vec<f32>,
}

impl Workspace {
    fn new(sizes: &[usize]) -> Self {
        let widest = sizes.iter().copied().max().unwrap_or(1);
        Self {
            outputs: sizes[1..].iter().map(|&n| vec![0.0; n * BLOCK]).collect(),
            delta: vec![0.0; widest * BLOCK],
            delta_prev: vec![0.0; widest * BLOCK],
            grad: vec![0.0; param_count(sizes)],
        }
    }
}

/// The batched forward/backward engine for one network shape.
#[derive(Clone, Debug)]
pub struct TrainKernel {
    sizes: Vec<usize>,
    shapes: Vec<LayerShape>,
    activations: Vec<Activation>,
    workspaces: Vec<Workspace>,
}

impl TrainKernel {
    /// A kernel for this network shape using `threads` threads (at least 1).
    pub fn new(sizes: &[usize], activations: &[Activation], threads: usize) -> Self {
        assert_eq!(
            activations.len() + 1,
            sizes.len(),
            "one activation per layer"
        );
        let threads = threads.max(1);
        Self {
            sizes: sizes.to_vec(),
            shapes: layer_shapes(sizes),
            activations: activations.to_vec(),
            workspaces: (0..threads).map(|_| Workspace::new(sizes)).collect(),
        }
    }

    /// The number of parameters of the network shape.
    pub fn param_count(&self) -> usize {
        param_count(&self.sizes)
    }

    /// The gradient of ½·Σ(y − t)² with respect to `params`, written to `grad`; returns Σ(y − t)².
    pub fn loss_and_gradient(
        &mut self,
        params: &[f32],
        patterns: &PackedPatterns,
        grad: &mut [f32],
    ) -> f64 {
        assert_eq!(params.len(), self.param_count());
        assert_eq!(grad.len(), self.param_count());
        assert_eq!(patterns.dim(), self.sizes[0], "pattern width");
        let blocks = patterns.blocks();
        let threads = self.workspaces.len().min(blocks.max(1));
        let per_thread = blocks.div_ceil(threads.max(1));
        let (shapes, activations) = (&self.shapes, &self.activations);
        let work = &mut self.workspaces[..threads];
        let sse = if threads <= 1 {
            let ws = &mut work[0];
            ws.grad.fill(0.0);
            (0..blocks)
                .map(|b| block_pass(shapes, activations, params, patterns, b, ws, true))
                .sum()
        } else {
            std::thread::scope(|scope| {
                let handles: Vec<_> = work
                    .iter_mut()
                    .enumerate()
                    .map(|(t, ws)| {
                        scope.spawn(move || {
                            ws.grad.fill(0.0);
                            let end = ((t + 1) * per_thread).min(blocks);
                            (t * per_thread..end)
                                .map(|b| {
                                    block_pass(shapes, activations, params, patterns, b, ws, true)
                                })
                                .sum::<f64>()
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().expect("kernel thread panicked"))
                    .sum()
            })
        };
        grad.copy_from_slice(&work[0].grad);
        for ws in &work[1..] {
            for (g, w) in grad.iter_mut().zip(&ws.grad) {
                *g += w;
            }
        }
        sse
    }

    /// The network's output for every pattern, written to `out` (one value per pattern).
    pub fn forward(&mut self, params: &[f32], patterns: &PackedPatterns, out: &mut [f32]) {
        assert_eq!(out.len(), patterns.len());
        let last = self.shapes.len() - 1;
        let ws = &mut self.workspaces[0];
        for b in 0..patterns.blocks() {
            block_pass(
                &self.shapes,
                &self.activations,
                params,
                patterns,
                b,
                ws,
                false,
            );
            let start = b * BLOCK;
            let n = BLOCK.min(patterns.len() - start);
            out[start..start + n].copy_from_slice(&ws.outputs[last][..n]);
        }
    }
}

/// Forward (and optionally backward) pass of one block; returns the block's Σ(y − t)².
#[inline]
fn block_pass(
    shapes: &[LayerShape],
    activations: &[Activation],
    params: &[f32],
    patterns: &PackedPatterns,
    block: usize,
    ws: &mut Workspace,
    backward: bool,
) -> f64 {
    let inputs = patterns.block_inputs(block);
    // Forward: outputs[l][j][lane] = act(b_j + Σ_i w_ji · in[i][lane]).
    for (l, (shape, &act)) in shapes.iter().zip(activations).enumerate() {
        let (before, rest) = ws.outputs.split_at_mut(l);
        let input: &[f32] = if l == 0 { inputs } else { &before[l - 1] };
        dense_forward(params, shape, act, input, &mut rest[0]);
    }
    let last = shapes.len() - 1;
    let range = block * BLOCK..(block + 1) * BLOCK;
    let (targets, mask) = (&patterns.targets[range.clone()], &patterns.mask[range]);
    let y = &ws.outputs[last][..BLOCK];
    let mut sse = 0.0f32;
    for lane in 0..BLOCK {
        let e = (y[lane] - targets[lane]) * mask[lane];
        sse += e * e;
        ws.delta[lane] = e * activations[last].derivative_from_output(y[lane]);
    }
    if backward {
        for l in (0..shapes.len()).rev() {
            let shape = &shapes[l];
            let input: &[f32] = if l == 0 { inputs } else { &ws.outputs[l - 1] };
            accumulate_gradient(shape, &ws.delta, input, &mut ws.grad);
            if l > 0 {
                back_propagate(
                    params,
                    shape,
                    activations[l - 1],
                    &ws.delta,
                    input,
                    &mut ws.delta_prev,
                );
                std::mem::swap(&mut ws.delta, &mut ws.delta_prev);
            }
        }
    }
    sse as f64
}

#[inline(always)]
fn dense_forward(
    params: &[f32],
    shape: &LayerShape,
    act: Activation,
    input: &[f32],
    output: &mut [f32],
) {
    let w = &params[shape.weights..shape.biases];
    let bias = &params[shape.biases..shape.biases + shape.outputs];
    for j in 0..shape.outputs {
        let mut z = [bias[j]; BLOCK];
        for i in 0..shape.inputs {
            let wji = w[j * shape.inputs + i];
            let x: &[f32; BLOCK] = input[i * BLOCK..(i + 1) * BLOCK].try_into().unwrap();
            for lane in 0..BLOCK {
                z[lane] += wji * x[lane];
            }
        }
        let out: &mut [f32; BLOCK] = (&mut output[j * BLOCK..(j + 1) * BLOCK])
            .try_into()
            .unwrap();
        for lane in 0..BLOCK {
            out[lane] = activate(act, z[lane]);
        }
    }
}

#[inline(always)]
fn activate(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Tanh => fast_tanh(x),
        other => other.apply(x),
    }
}

#[inline(always)]
fn accumulate_gradient(shape: &LayerShape, delta: &[f32], input: &[f32], grad: &mut [f32]) {
    for j in 0..shape.outputs {
        let d: &[f32; BLOCK] = delta[j * BLOCK..(j + 1) * BLOCK].try_into().unwrap();
        grad[shape.biases + j] += d.iter().sum::<f32>();
        for i in 0..shape.inputs {
            let x: &[f32; BLOCK] = input[i * BLOCK..(i + 1) * BLOCK].try_into().unwrap();
            let mut acc = 0.0f32;
            for lane in 0..BLOCK {
                acc += d[lane] * x[lane];
            }
            grad[shape.weights + j * shape.inputs + i] += acc;
        }
    }
}

#[inline(always)]
fn back_propagate(
    params: &[f32],
    shape: &LayerShape,
    input_act: Activation,
    delta: &[f32],
    input: &[f32],
    delta_prev: &mut [f32],
) {
    let w = &params[shape.weights..shape.biases];
    for i in 0..shape.inputs {
        let mut acc = [0.0f32; BLOCK];
        for j in 0..shape.outputs {
            let wji = w[j * shape.inputs + i];
            let d: &[f32; BLOCK] = delta[j * BLOCK..(j + 1) * BLOCK].try_into().unwrap();
            for lane in 0..BLOCK {
                acc[lane] += wji * d[lane];
            }
        }
        let x: &[f32; BLOCK] = input[i * BLOCK..(i + 1) * BLOCK].try_into().unwrap();
        let out: &mut [f32; BLOCK] = (&mut delta_prev[i * BLOCK..(i + 1) * BLOCK])
            .try_into()
            .unwrap();
        for lane in 0..BLOCK {
            out[lane] = acc[lane] * input_act.derivative_from_output(x[lane]);
        }
    }
}

/// tanh as a rational function that vectorises (the libm call does not); accurate to a few
/// f32 ulps over the whole line (the constants are the minimax fit used by Eigen and XLA).
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.998_811_7;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_671_5e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525_2e-3;
    const B2: f32 = 2.268_434_7e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x2.mul_add(A13, A11);
    let p = x2.mul_add(p, A9);
    let p = x2.mul_add(p, A7);
    let p = x2.mul_add(p, A5);
    let p = x2.mul_add(p, A3);
    let p = x2.mul_add(p, A1);
    let p = x * p;
    let q = x2.mul_add(B6, B4);
    let q = x2.mul_add(q, B2);
    let q = x2.mul_add(q, B0);
    p / q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_tanh_matches_std_tanh() {
        let mut worst = 0.0f32;
        for i in -20_000..=20_000 {
            let x = i as f32 * 1e-3;
            worst = worst.max((fast_tanh(x) - x.tanh()).abs());
        }
        assert!(worst < 2e-6, "worst error {worst}");
    }

    #[test]
    fn kernel_matches_the_f64_reference_on_a_ragged_batch() {
        use crate::linalg;
        use crate::mlp::Mlp;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for output in [Activation::Sigmoid, Activation::Linear] {
            let sizes = vec![8, 20, 20, 1];
            let acts = vec![Activation::Tanh, Activation::Tanh, output];
            let mlp = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
            let n = 101; // not a multiple of BLOCK
            let inputs: Vec<f32> = (0..n * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
            let targets: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
            let packed = PackedPatterns::new(8, &inputs, &targets);
            for threads in [1, 2, 3] {
                let mut kernel = TrainKernel::new(&sizes, &acts, threads);
                let mut grad = vec![0.0; kernel.param_count()];
                let sse = kernel.loss_and_gradient(mlp.params(), &packed, &mut grad);
                let (ref_sse, ref_grad) = linalg::loss_and_gradient(&mlp, &inputs, &targets);
                assert!(
                    (sse - ref_sse).abs() < 1e-4 * (1.0 + ref_sse),
                    "{sse} vs {ref_sse}"
                );
                for (k, (g, r)) in grad.iter().zip(&ref_grad).enumerate() {
                    assert!(
                        (*g as f64 - r).abs() < 1e-4 * (1.0 + r.abs()),
                        "parameter {k}: kernel {g} reference {r}"
                    );
                }
                let mut out = vec![0.0; n];
                kernel.forward(mlp.params(), &packed, &mut out);
                for (y, r) in out.iter().zip(linalg::forward(&mlp, &inputs)) {
                    assert!((*y as f64 - r).abs() < 1e-5, "{y} vs {r}");
                }
            }
        }
    }

    #[test]
    fn packing_pads_the_last_block_and_keeps_the_order() {
        let inputs: Vec<f32> = (0..2 * 40).map(|v| v as f32).collect();
        let targets: Vec<f32> = (0..40).map(|v| v as f32).collect();
        let packed = PackedPatterns::new(2, &inputs, &targets);
        assert_eq!(packed.blocks(), 2);
        // Pattern 33 is lane 1 of block 1: feature 0 = 66, feature 1 = 67.
        let block = packed.block_inputs(1);
        assert_eq!(block[1], 66.0);
        assert_eq!(block[BLOCK + 1], 67.0);
        assert_eq!(packed.mask.iter().sum::<f32>(), 40.0);
    }
}
