//! The fast f32 training kernel: batched forward and backward passes over the whole pattern set.
//!
//! Layers of 10 to 20 units are far too narrow for a general matrix product to pay off (per-call
//! overhead and memory traffic dominate), so patterns are packed once into blocks of
//! [`BLOCK`] patterns, stored feature-major inside each block, and every layer is computed for
//! a whole block with the pattern index in the vector lanes ([`layers`] has the register-tiled
//! loops, with the activation fused into the product). The loops are compiled for AVX-512 and
//! for AVX2 + FMA and chosen at run time ([`simd`]). A training pass runs forward and
//! back-propagation block by block over a chunk (`CHUNK`) of blocks, whose activations and
//! deltas stay in a per-thread workspace (on cache lines, `aligned`), then adds the chunk's
//! weight gradients with the accumulators held in registers; nothing is allocated per epoch.
//! Threads split the blocks and sum their gradients at the end.
//!
//! [`crate::linalg`] holds the f64 reference this kernel is tested against.

mod aligned;
mod layers;
#[cfg_attr(feature = "rayon-pool", allow(dead_code))]
mod pool;
#[cfg(feature = "rayon-pool")]
mod rayon_pool;
pub mod simd;
mod values;

use std::ops::Range;

use aligned::AlignedBuf;
pub(crate) use layers::{activate as layer_activate, dense_tile as layer_dense_tile};
use pool::Disjoint;
#[cfg(not(feature = "rayon-pool"))]
use pool::Pool;
#[cfg(feature = "rayon-pool")]
use rayon_pool::Pool;
pub use simd::Isa;
use simd::{Portable, Simd};

use crate::activation::Activation;
use crate::mlp::{LayerShape, layer_shapes, param_count};

/// Patterns per block: the SIMD lanes of the inner loops.
pub const BLOCK: usize = 64;

/// Blocks per chunk of a training pass: the forward and backward passes run block by block and
/// keep every block's activations and deltas, then the weight gradients are accumulated over
/// the whole chunk, so each gradient accumulator is loaded and stored once per chunk instead of
/// once per block, and is not evicted from L1 by the activations in between.
const CHUNK: usize = 4;

/// A pattern set packed for the kernel: inputs feature-major per block, padded to whole blocks.
#[derive(Clone, Debug)]
pub struct PackedPatterns {
    dim: usize,
    len: usize,
    inputs: AlignedBuf,
    targets: AlignedBuf,
    mask: AlignedBuf,
}

impl PackedPatterns {
    /// Packs `len` patterns with `dim` inputs each (`inputs` row-major) and their targets.
    pub fn new(dim: usize, inputs: &[f32], targets: &[f32]) -> Self {
        let len = targets.len();
        assert_eq!(inputs.len(), len * dim, "inputs must be len × dim");
        let blocks = len.div_ceil(BLOCK);
        let mut packed = AlignedBuf::zeroed(blocks * BLOCK * dim);
        let mut t = AlignedBuf::zeroed(blocks * BLOCK);
        let mut mask = AlignedBuf::zeroed(blocks * BLOCK);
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

    /// Room for `capacity` patterns of `dim` inputs, holding none: a buffer for [`Self::gather`].
    pub fn with_capacity(dim: usize, capacity: usize) -> Self {
        let room = capacity.div_ceil(BLOCK) * BLOCK;
        Self {
            dim,
            len: 0,
            inputs: AlignedBuf::zeroed(room * dim),
            targets: AlignedBuf::zeroed(room),
            mask: AlignedBuf::zeroed(room),
        }
    }

    /// Makes `into` hold the patterns `rows` of `self`, in that order (a minibatch), reusing its
    /// buffers; they grow when `rows` does not fit. Panics on a row out of range.
    pub fn gather(&self, rows: &[u32], into: &mut PackedPatterns) {
        let dim = self.dim;
        if into.dim != dim || into.mask.len() < rows.len() {
            *into = PackedPatterns::with_capacity(dim, rows.len());
        }
        for (p, &row) in rows.iter().enumerate() {
            let row = row as usize;
            assert!(row < self.len, "row {row} of {} patterns", self.len);
            let (from_block, from_lane) = (row / BLOCK, row % BLOCK);
            let (to_block, to_lane) = (p / BLOCK, p % BLOCK);
            let from = from_block * BLOCK * dim + from_lane;
            let to = to_block * BLOCK * dim + to_lane;
            for f in 0..dim {
                into.inputs[to + f * BLOCK] = self.inputs[from + f * BLOCK];
            }
            into.targets[p] = self.targets[row];
            into.mask[p] = 1.0;
        }
        // The rest of the last block is padding: masked out, its (finite) inputs left as they were.
        let padded = rows.len().div_ceil(BLOCK) * BLOCK;
        into.mask[rows.len()..padded].fill(0.0);
        into.targets[rows.len()..padded].fill(0.0);
        into.len = rows.len();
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
        self.chunk_inputs(block, 1)
    }

    /// The inputs of `blocks` consecutive blocks from `first`, block after block.
    fn chunk_inputs(&self, first: usize, blocks: usize) -> &[f32] {
        let size = BLOCK * self.dim;
        &self.inputs[first * size..(first + blocks) * size]
    }
}

/// The network description the block routines need.
#[derive(Clone, Debug)]
struct Net {
    shapes: Vec<LayerShape>,
    activations: Vec<Activation>,
    params: usize,
}

/// Per-thread buffers: the activations and deltas of every layer for one chunk of blocks, and the
/// per-lane gradient accumulators. Allocated once per kernel, so an epoch allocates nothing.
/// Aligned to two cache lines, so the threads' workspaces (kept side by side, and written per
/// block) never share a line or a prefetched pair.
#[derive(Clone, Debug)]
#[repr(align(128))]
struct Workspace {
    /// `outputs[l]` holds layer l's activations for a chunk: block after block, each unit-major
    /// (`units × BLOCK`), like the packed inputs.
    outputs: Vec<AlignedBuf>,
    /// `deltas[l]`: the error terms of layer l's units, laid out as `outputs[l]`.
    deltas: Vec<AlignedBuf>,
    /// `lanes[p·LANES + k]`: lane k's share of parameter p's gradient.
    lanes: AlignedBuf,
    /// This thread's gradient (the lanes summed) and Σ(y − t)² after a training pass.
    grad: Vec<f32>,
    sse: f64,
}

/// The widest vector any instruction set uses, which sizes the lane accumulators.
const MAX_LANES: usize = 16;

impl Workspace {
    fn new(sizes: &[usize]) -> Self {
        let chunk = |&n: &usize| AlignedBuf::zeroed(CHUNK * n * BLOCK);
        Self {
            outputs: sizes[1..].iter().map(chunk).collect(),
            deltas: sizes[1..].iter().map(chunk).collect(),
            lanes: AlignedBuf::zeroed(param_count(sizes) * MAX_LANES),
            grad: vec![0.0; param_count(sizes)],
            sse: 0.0,
        }
    }

    /// Sums the lane accumulators of `lanes` lanes into `grad`.
    fn reduce_lanes(&mut self, lanes: usize) {
        for (g, chunk) in self.grad.iter_mut().zip(self.lanes.chunks_exact(lanes)) {
            *g = chunk.iter().sum();
        }
    }
}

/// The batched forward/backward engine for one network shape.
#[derive(Clone, Debug)]
pub struct TrainKernel {
    sizes: Vec<usize>,
    net: Net,
    isa: Isa,
    workspaces: Vec<Workspace>,
    /// The threads the passes run on (as many as workspaces).
    pool: Pool,
    /// The first layer's per-action terms of [`TrainKernel::min_over_actions`], kept to reuse.
    action_terms: Vec<f32>,
}

impl TrainKernel {
    /// A kernel for this network shape using `threads` threads (at least 1), on the best
    /// instruction set this CPU has.
    pub fn new(sizes: &[usize], activations: &[Activation], threads: usize) -> Self {
        assert_eq!(
            activations.len() + 1,
            sizes.len(),
            "one activation per layer"
        );
        let threads = threads.max(1);
        Self {
            sizes: sizes.to_vec(),
            net: Net {
                shapes: layer_shapes(sizes),
                activations: activations.to_vec(),
                params: param_count(sizes),
            },
            isa: Isa::detect(),
            workspaces: (0..threads).map(|_| Workspace::new(sizes)).collect(),
            pool: Pool::new(threads),
            action_terms: Vec::new(),
        }
    }

    /// The same kernel on another instruction set; `None` when this CPU lacks it.
    pub fn with_isa(mut self, isa: Isa) -> Option<Self> {
        isa.is_supported().then(|| {
            self.isa = isa;
            self
        })
    }

    /// The instruction set the kernel runs on.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The number of threads the batch is split over.
    pub fn threads(&self) -> usize {
        self.workspaces.len()
    }

    /// The number of network inputs.
    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    /// The number of parameters of the network shape.
    pub fn param_count(&self) -> usize {
        self.net.params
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
        let split = Split::new(patterns.blocks(), self.pool.threads());
        let (net, isa) = (&self.net, self.isa);
        let slots = Disjoint::new(&mut self.workspaces);
        self.pool.run(&|t| {
            if t >= split.active {
                return;
            }
            // SAFETY: thread t alone uses workspace t.
            let ws = unsafe { slots.item(t) };
            let pass = Pass::Train;
            ws.sse = run_blocks(isa, net, params, patterns, split.blocks(t), ws, pass);
            ws.reduce_lanes(isa_lanes(isa));
        });
        let active = &self.workspaces[..split.active];
        grad.copy_from_slice(&active[0].grad);
        for ws in &active[1..] {
            for (g, w) in grad.iter_mut().zip(&ws.grad) {
                *g += w;
            }
        }
        active.iter().map(|ws| ws.sse).sum()
    }

    /// The network's output for every pattern, written to `out` (one value per pattern).
    pub fn forward(&mut self, params: &[f32], patterns: &PackedPatterns, out: &mut [f32]) {
        assert_eq!(patterns.dim(), self.sizes[0], "pattern width");
        self.per_pattern(params, patterns, out, Output::Forward);
    }

    /// `V(s) = min_a Q̂(s, a)` for every state of `states` (scaled state inputs, packed with
    /// `dim` = the network's state part), where action `a`'s scaled input features are
    /// `actions[a·k .. (a+1)·k]` with `k` = network inputs − state size. Written to `out`.
    ///
    /// The state's share of the first layer is computed once per state, not once per action.
    pub fn min_over_actions(
        &mut self,
        params: &[f32],
        states: &PackedPatterns,
        actions: &[f32],
        out: &mut [f32],
    ) {
        let state_dim = states.dim();
        let inputs = self.sizes[0];
        assert!(state_dim <= inputs, "states wider than the network input");
        let features = inputs - state_dim;
        assert!(
            (features == 0 && actions.is_empty())
                || (features > 0 && !actions.is_empty() && actions.len().is_multiple_of(features)),
            "actions must hold whole rows of {features} features"
        );
        let first = self.net.shapes[0];
        self.action_terms.clear();
        for action in actions.chunks(features.max(1)) {
            for j in 0..first.outputs {
                let row = &params[first.weights + j * inputs..first.weights + (j + 1) * inputs];
                let term: f32 = row[state_dim..]
                    .iter()
                    .zip(action)
                    .map(|(w, x)| w * x)
                    .sum();
                self.action_terms.push(params[first.biases + j] + term);
            }
        }
        if actions.is_empty() {
            self.action_terms
                .extend_from_slice(&params[first.biases..first.biases + first.outputs]);
        }
        let terms = std::mem::take(&mut self.action_terms);
        self.per_pattern(
            params,
            states,
            out,
            Output::MinOverActions(state_dim, &terms),
        );
        self.action_terms = terms;
    }

    /// Runs a forward-only pass that yields one value per pattern, split over the threads.
    fn per_pattern(
        &mut self,
        params: &[f32],
        patterns: &PackedPatterns,
        out: &mut [f32],
        output: Output<'_>,
    ) {
        assert_eq!(params.len(), self.param_count());
        assert_eq!(out.len(), patterns.len(), "one output per pattern");
        let split = Split::new(patterns.blocks(), self.pool.threads());
        let (net, isa) = (&self.net, self.isa);
        let slots = Disjoint::new(&mut self.workspaces);
        let len = out.len();
        let outs = Disjoint::new(out);
        self.pool.run(&|t| {
            if t >= split.active {
                return;
            }
            let blocks = split.blocks(t);
            let (start, end) = (
                (blocks.start * BLOCK).min(len),
                (blocks.end * BLOCK).min(len),
            );
            // SAFETY: thread t alone uses workspace t and the outputs of its own blocks.
            let (ws, chunk) = unsafe { (slots.item(t), outs.range(start, end)) };
            let pass = Pass::PerPattern(output, chunk);
            run_blocks(isa, net, params, patterns, blocks, ws, pass);
        });
    }
}

/// Contiguous ranges of blocks, one per thread that has any.
#[derive(Clone, Copy, Debug)]
struct Split {
    /// Blocks in all.
    blocks: usize,
    /// Blocks per thread (the last may have fewer).
    per_thread: usize,
    /// Threads with work: at most one per block.
    active: usize,
}

impl Split {
    fn new(blocks: usize, threads: usize) -> Self {
        let active = threads.min(blocks).max(1);
        Self {
            blocks,
            per_thread: blocks.div_ceil(active),
            active,
        }
    }

    /// Thread t's blocks.
    fn blocks(&self, t: usize) -> Range<usize> {
        (t * self.per_thread).min(self.blocks)..((t + 1) * self.per_thread).min(self.blocks)
    }
}

/// What a forward-only pass yields per pattern.
#[derive(Clone, Copy, Debug)]
enum Output<'a> {
    /// The network output.
    Forward,
    /// The least output over the actions: the state width and the first layer's action terms.
    MinOverActions(usize, &'a [f32]),
}

/// The work of one thread over its blocks.
#[derive(Debug)]
enum Pass<'a> {
    /// Forward and backward: Σ(y − t)² returned, the gradient left in the lane accumulators.
    Train,
    /// Forward only, one value per pattern written to the slice (the blocks' patterns in order).
    PerPattern(Output<'a>, &'a mut [f32]),
}

fn isa_lanes(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 16,
        Isa::Avx2 | Isa::Portable => 8,
    }
}

/// Runs the blocks of `range` on `isa`: with `out`, the forward pass written to `out` (the
/// range's patterns, in order); without, the forward and backward pass into `ws.lanes`,
/// returning Σ(y − t)².
fn run_blocks(
    isa: Isa,
    net: &Net,
    params: &[f32],
    patterns: &PackedPatterns,
    range: Range<usize>,
    ws: &mut Workspace,
    pass: Pass<'_>,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use simd::{Avx2, Avx512};
        if isa == Isa::Avx512
            && let Some(s) = Avx512::new()
        {
            // SAFETY: the token proves the CPU has AVX-512F and DQ (which imply AVX2 and FMA).
            return unsafe { run_avx512(s, net, params, patterns, range, ws, pass) };
        }
        if matches!(isa, Isa::Avx512 | Isa::Avx2)
            && let Some(s) = Avx2::new()
        {
            // SAFETY: the token proves the CPU has AVX2 and FMA.
            return unsafe { run_avx2(s, net, params, patterns, range, ws, pass) };
        }
    }
    let _ = isa;
    run_generic::<Portable, 2, 2>(Portable, net, params, patterns, range, ws, pass)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx2,fma")]
fn run_avx512(
    s: simd::Avx512,
    net: &Net,
    params: &[f32],
    patterns: &PackedPatterns,
    range: Range<usize>,
    ws: &mut Workspace,
    pass: Pass<'_>,
) -> f64 {
    // 32 registers: 4 units × 4 vectors (the whole block) of forward and back-propagation
    // accumulators, 4 × 4 gradient accumulators.
    run_generic::<simd::Avx512, 4, 4>(s, net, params, patterns, range, ws, pass)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2(
    s: simd::Avx2,
    net: &Net,
    params: &[f32],
    patterns: &PackedPatterns,
    range: Range<usize>,
    ws: &mut Workspace,
    pass: Pass<'_>,
) -> f64 {
    // 16 registers: 4 × 2 forward accumulators, 2 × 4 gradient accumulators.
    run_generic::<simd::Avx2, 2, 2>(s, net, params, patterns, range, ws, pass)
}

#[inline(always)]
fn run_generic<S: Simd, const C: usize, const JG: usize>(
    s: S,
    net: &Net,
    params: &[f32],
    patterns: &PackedPatterns,
    range: Range<usize>,
    ws: &mut Workspace,
    pass: Pass<'_>,
) -> f64 {
    let layers = net.shapes.len();
    let last = layers - 1;
    let first = range.start;
    let out = match pass {
        Pass::Train => None,
        Pass::PerPattern(output, out) => Some((output, out)),
    };
    if let Some((output, out)) = out {
        for block in range {
            let inputs = patterns.block_inputs(block);
            let start = (block - first) * BLOCK;
            let n = BLOCK.min(out.len() - start);
            let values: &[f32] = match output {
                Output::Forward => {
                    forward_block::<S, C>(s, net, params, inputs, &mut ws.outputs, 0);
                    &ws.outputs[last]
                }
                Output::MinOverActions(state_dim, terms) => {
                    values::min_over_actions::<S, C>(s, net, params, state_dim, inputs, terms, ws)
                }
            };
            out[start..start + n].copy_from_slice(&values[..n]);
        }
        return 0.0;
    }
    let lanes = &mut ws.lanes[..net.params * S::LANES];
    lanes.fill(0.0);
    let mut sse = 0.0f64;
    let mut start = range.start;
    while start < range.end {
        let blocks = CHUNK.min(range.end - start);
        for k in 0..blocks {
            let block = start + k;
            let inputs = patterns.block_inputs(block);
            forward_block::<S, C>(s, net, params, inputs, &mut ws.outputs, k);
            let at = block * BLOCK..(block + 1) * BLOCK;
            let units = net.shapes[last].outputs;
            sse += layers::output_error(
                s,
                net.activations[last],
                block_of(&ws.outputs[last], units, k),
                &patterns.targets[at.clone()],
                &patterns.mask[at],
                block_of_mut(&mut ws.deltas[last], units, k),
            ) as f64;
            for l in (1..layers).rev() {
                let shape = &net.shapes[l];
                let (below, from_l) = ws.deltas.split_at_mut(l);
                layers::back_propagate::<S, C>(
                    s,
                    params,
                    shape,
                    net.activations[l - 1],
                    block_of(&from_l[0], shape.outputs, k),
                    block_of(&ws.outputs[l - 1], shape.inputs, k),
                    block_of_mut(&mut below[l - 1], shape.inputs, k),
                );
            }
        }
        for l in 0..layers {
            let shape = &net.shapes[l];
            let input: &[f32] = if l == 0 {
                patterns.chunk_inputs(start, blocks)
            } else {
                &ws.outputs[l - 1][..blocks * shape.inputs * BLOCK]
            };
            let delta = &ws.deltas[l][..blocks * shape.outputs * BLOCK];
            layers::accumulate_gradient::<S, JG>(s, shape, blocks, delta, input, lanes);
        }
        start += blocks;
    }
    sse
}

/// Block `k` of a chunk buffer of `units` rows per block.
#[inline(always)]
fn block_of(buf: &[f32], units: usize, k: usize) -> &[f32] {
    &buf[k * units * BLOCK..(k + 1) * units * BLOCK]
}

/// Block `k` of a chunk buffer of `units` rows per block, to write.
#[inline(always)]
fn block_of_mut(buf: &mut [f32], units: usize, k: usize) -> &mut [f32] {
    &mut buf[k * units * BLOCK..(k + 1) * units * BLOCK]
}

/// Every layer's forward pass for one block, into block `k` of the workspace's chunk.
#[inline(always)]
fn forward_block<S: Simd, const C: usize>(
    s: S,
    net: &Net,
    params: &[f32],
    inputs: &[f32],
    outputs: &mut [AlignedBuf],
    k: usize,
) {
    for (l, shape) in net.shapes.iter().enumerate() {
        let (before, rest) = outputs.split_at_mut(l);
        let input: &[f32] = if l == 0 {
            inputs
        } else {
            block_of(&before[l - 1], shape.inputs, k)
        };
        let output = block_of_mut(&mut rest[0], shape.outputs, k);
        layers::forward::<S, C>(s, params, shape, net.activations[l], input, output);
    }
}

/// The coefficients of the rational tanh, shared by the scalar and the vector versions:
/// `tanh(x) ≈ x·P(x²)/Q(x²)` on `[−CLAMP, CLAMP]`, P of degree 4 and Q of degree 3 (with
/// `Q(0) = 1`), a minimax fit of the absolute error computed for this kernel by
/// `bench/scripts/fit_tanh.py`. Its error in f32 is at most 5e-7, against about 1e-7 for the
/// degree-(13, 6) fit Eigen and XLA use, for two fewer operations per tanh (15 against 17): the
/// tanh is half the arithmetic of the target computation and a fifth of a fit.
#[allow(clippy::excessive_precision)]
mod tanh_coefficients {
    pub const CLAMP: f32 = 8.0;
    pub const P0: f32 = 9.999_990_650_845_238_5e-1;
    pub const P1: f32 = 1.269_978_527_888_138_7e-1;
    pub const P2: f32 = 2.684_498_630_817_554_9e-3;
    pub const P3: f32 = 7.083_472_854_188_447_9e-6;
    pub const P4: f32 = -6.020_030_987_975_538_7e-9;
    pub const Q1: f32 = 4.603_277_803_161_515_1e-1;
    pub const Q2: f32 = 2.279_740_545_453_629_7e-2;
    pub const Q3: f32 = 1.952_994_944_308_566_0e-4;
}

/// tanh as a rational function that vectorises (the libm call does not); absolute error at most
/// 5e-7 over the whole line. Plain multiplies and adds, not `mul_add`, which is a slow library
/// call on baseline x86-64.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    use tanh_coefficients::*;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x2 * P4 + P3;
    let p = x2 * p + P2;
    let p = x2 * p + P1;
    let p = x2 * p + P0;
    let p = x * p;
    let q = x2 * Q3 + Q2;
    let q = x2 * q + Q1;
    let q = x2 * q + 1.0;
    p / q
}

/// What the kernel needs of its pool, checked on the one this build uses (its own, or rayon's
/// with the `rayon-pool` feature).
#[cfg(test)]
mod pool_contract {
    use super::Pool;
    use std::panic::{AssertUnwindSafe, catch_unwind};
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_index_runs_once_per_job() {
        for threads in [1, 2, 3] {
            let mut pool = Pool::new(threads);
            let counts: Vec<AtomicUsize> = (0..threads).map(|_| AtomicUsize::new(0)).collect();
            for _ in 0..1000 {
                pool.run(&|t| {
                    counts[t].fetch_add(1, Ordering::Relaxed);
                });
            }
            for c in &counts {
                assert_eq!(c.load(Ordering::Relaxed), 1000);
            }
        }
    }

    #[test]
    fn a_panicking_share_is_reported_to_the_caller_and_the_pool_still_works() {
        let mut pool = Pool::new(2);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            pool.run(&|t| {
                if t == 1 {
                    panic!("share 1 fails");
                }
            })
        }));
        assert!(caught.is_err());
        let hits = AtomicUsize::new(0);
        pool.run(&|_| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 2);
    }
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
        assert!(worst < 6e-7, "worst error {worst}");
    }

    #[test]
    fn kernel_matches_the_f64_reference_on_a_ragged_batch() {
        use crate::linalg;
        use crate::mlp::Mlp;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (tanh, relu) = (Activation::Tanh, Activation::Relu);
        for acts in [
            vec![tanh, tanh, Activation::Sigmoid],
            vec![tanh, tanh, Activation::Linear],
            vec![relu, tanh, Activation::Sigmoid],
            vec![relu, relu, Activation::Linear],
        ] {
            let sizes = vec![8, 20, 20, 1];
            let mlp = Mlp::random(sizes.clone(), acts.clone(), 1.0, &mut rng);
            let n = 101; // not a multiple of BLOCK
            let inputs: Vec<f32> = (0..n * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
            let targets: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
            let packed = PackedPatterns::new(8, &inputs, &targets);
            for (threads, isa) in [1, 2, 3]
                .into_iter()
                .flat_map(|t| Isa::supported().into_iter().map(move |isa| (t, isa)))
            {
                let mut kernel = TrainKernel::new(&sizes, &acts, threads)
                    .with_isa(isa)
                    .expect("a supported instruction set");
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
                        "{isa:?}, {threads} threads, parameter {k}: kernel {g} reference {r}"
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
    fn a_gathered_minibatch_is_the_same_patterns_packed_afresh() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (n, dim) = (3 * BLOCK + 5, 3);
        let inputs: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let targets: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
        let packed = PackedPatterns::new(dim, &inputs, &targets);
        let mut batch = PackedPatterns::with_capacity(dim, 2 * BLOCK);
        // A full-size batch first, then a shorter one into the same buffers.
        for rows in [
            (0..2 * BLOCK as u32).rev().collect::<Vec<_>>(),
            vec![7, n as u32 - 1, 0],
        ] {
            packed.gather(&rows, &mut batch);
            let picked_inputs: Vec<f32> = rows
                .iter()
                .flat_map(|&r| inputs[r as usize * dim..(r as usize + 1) * dim].to_vec())
                .collect();
            let picked_targets: Vec<f32> = rows.iter().map(|&r| targets[r as usize]).collect();
            let fresh = PackedPatterns::new(dim, &picked_inputs, &picked_targets);
            assert_eq!(batch.len(), rows.len());
            let live = |p: &PackedPatterns| -> Vec<f32> {
                (0..p.len())
                    .flat_map(|q| {
                        let base = (q / BLOCK) * BLOCK * dim + q % BLOCK;
                        (0..dim).map(move |f| base + f * BLOCK)
                    })
                    .map(|i| p.inputs[i])
                    .collect()
            };
            assert_eq!(live(&batch), live(&fresh));
            let padded = fresh.mask.len();
            assert_eq!(batch.mask[..padded], fresh.mask[..]);
            assert_eq!(batch.targets[..padded], fresh.targets[..]);
        }
    }

    #[test]
    fn packing_pads_the_last_block_and_keeps_the_order() {
        let n = BLOCK + 8;
        let inputs: Vec<f32> = (0..2 * n).map(|v| v as f32).collect();
        let targets: Vec<f32> = (0..n).map(|v| v as f32).collect();
        let packed = PackedPatterns::new(2, &inputs, &targets);
        assert_eq!(packed.blocks(), 2);
        // Pattern BLOCK + 1 is lane 1 of block 1; its features are 2·(BLOCK + 1) and one more.
        let block = packed.block_inputs(1);
        assert_eq!(block[1], 2.0 * (BLOCK + 1) as f32);
        assert_eq!(block[BLOCK + 1], 2.0 * (BLOCK + 1) as f32 + 1.0);
        assert_eq!(packed.mask.iter().sum::<f32>(), n as f32);
    }
}
