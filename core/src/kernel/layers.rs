//! The per-block layer routines, generic over the vector instruction set.
//!
//! A block holds [`BLOCK`] patterns; every activation row is unit-major (`units × BLOCK`, the
//! pattern index fastest), so one vector holds one unit for [`Simd::LANES`] patterns. The loops
//! are register-tiled: a forward tile keeps `JG` units × `C` vectors of accumulators in
//! registers while it streams the inputs, so every loaded input vector feeds `JG` fused
//! multiply-adds, and the activation is applied before the tile is stored. Weight gradients
//! are accumulated per lane (one vector per parameter, reduced once per epoch), which avoids a
//! horizontal sum per parameter per block, over a chunk of blocks at a time, so a gradient tile
//! loads and stores its accumulators once per chunk.
//!
//! No closures here (`array::from_fn` and friends): a closure is a function of its own without
//! the caller's `#[target_feature]`s, so the intrinsics inside it would not be inlined.

use super::BLOCK;
use super::simd::{Simd, sigmoid, tanh};
use crate::activation::Activation;
use crate::mlp::LayerShape;

/// An activation function as a type: the tile loops are compiled once per function, with no
/// branch on the activation per vector.
pub trait Unit {
    /// The activation of a vector of pre-activations.
    fn activate<S: Simd>(s: S, z: S::V) -> S::V;
    /// The activation's derivative, from the unit's output `y`.
    fn derivative<S: Simd>(s: S, y: S::V) -> S::V;
}

/// `tanh`, with derivative `1 − y²`.
pub struct TanhUnit;
/// The logistic sigmoid, with derivative `y·(1 − y)`.
pub struct SigmoidUnit;
/// The identity, with derivative 1.
pub struct LinearUnit;
/// The rectifier `max(z, 0)`, with derivative 1 where `y > 0` and 0 elsewhere.
pub struct ReluUnit;

impl Unit for TanhUnit {
    #[inline(always)]
    fn activate<S: Simd>(s: S, z: S::V) -> S::V {
        tanh(s, z)
    }
    #[inline(always)]
    fn derivative<S: Simd>(s: S, y: S::V) -> S::V {
        s.sub(s.splat(1.0), s.mul(y, y))
    }
}

impl Unit for SigmoidUnit {
    #[inline(always)]
    fn activate<S: Simd>(s: S, z: S::V) -> S::V {
        sigmoid(s, z)
    }
    #[inline(always)]
    fn derivative<S: Simd>(s: S, y: S::V) -> S::V {
        s.mul(y, s.sub(s.splat(1.0), y))
    }
}

impl Unit for LinearUnit {
    #[inline(always)]
    fn activate<S: Simd>(_: S, z: S::V) -> S::V {
        z
    }
    #[inline(always)]
    fn derivative<S: Simd>(s: S, _: S::V) -> S::V {
        s.splat(1.0)
    }
}

impl Unit for ReluUnit {
    #[inline(always)]
    fn activate<S: Simd>(s: S, z: S::V) -> S::V {
        s.max(z, s.splat(0.0))
    }
    #[inline(always)]
    fn derivative<S: Simd>(s: S, y: S::V) -> S::V {
        s.positive(y)
    }
}

/// The activation applied to a vector of pre-activations, chosen at run time (for loops that
/// apply it once per vector of outputs, not per multiply-add).
#[inline(always)]
pub fn activate<S: Simd>(s: S, act: Activation, z: S::V) -> S::V {
    match act {
        Activation::Tanh => TanhUnit::activate(s, z),
        Activation::Sigmoid => SigmoidUnit::activate(s, z),
        Activation::Linear => LinearUnit::activate(s, z),
        Activation::Relu => ReluUnit::activate(s, z),
    }
}

/// The activation's derivative from the unit's output `y`, chosen at run time.
#[inline(always)]
fn derivative<S: Simd>(s: S, act: Activation, y: S::V) -> S::V {
    match act {
        Activation::Tanh => TanhUnit::derivative(s, y),
        Activation::Sigmoid => SigmoidUnit::derivative(s, y),
        Activation::Linear => LinearUnit::derivative(s, y),
        Activation::Relu => ReluUnit::derivative(s, y),
    }
}

/// `output[j] = act(b_j + Σ_i w_ji · input[i])` for one block.
#[inline(always)]
pub fn forward<S: Simd, const C: usize>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    act: Activation,
    input: &[f32],
    output: &mut [f32],
) {
    match act {
        Activation::Tanh => forward_with::<S, C, TanhUnit>(s, params, shape, input, output),
        Activation::Sigmoid => forward_with::<S, C, SigmoidUnit>(s, params, shape, input, output),
        Activation::Linear => forward_with::<S, C, LinearUnit>(s, params, shape, input, output),
        Activation::Relu => forward_with::<S, C, ReluUnit>(s, params, shape, input, output),
    }
}

#[inline(always)]
fn forward_with<S: Simd, const C: usize, A: Unit>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    input: &[f32],
    output: &mut [f32],
) {
    let mut col = 0;
    while col < BLOCK {
        let mut j = 0;
        while j + 4 <= shape.outputs {
            forward_tile::<S, C, 4, A>(s, params, shape, j, col, input, output);
            j += 4;
        }
        while j < shape.outputs {
            forward_tile::<S, C, 1, A>(s, params, shape, j, col, input, output);
            j += 1;
        }
        col += C * S::LANES;
    }
}

/// Units `j0 .. j0 + JG`, patterns `col .. col + C·LANES` of one block.
#[inline(always)]
fn forward_tile<S: Simd, const C: usize, const JG: usize, A: Unit>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    j0: usize,
    col: usize,
    input: &[f32],
    output: &mut [f32],
) {
    let n = shape.inputs;
    let w = &params[shape.weights + j0 * n..shape.weights + (j0 + JG) * n];
    let bias = &params[shape.biases + j0..shape.biases + j0 + JG];
    // The extents of every unchecked access below, checked once.
    assert!(col + C * S::LANES <= BLOCK && input.len() >= n * BLOCK);
    assert!(output.len() >= (j0 + JG) * BLOCK);
    let mut acc = [[s.splat(0.0); C]; JG];
    for (g, row) in acc.iter_mut().enumerate() {
        *row = [s.splat(bias[g]); C];
    }
    let (x_ptr, w_ptr) = (input.as_ptr(), w.as_ptr());
    for i in 0..n {
        let mut x = [s.splat(0.0); C];
        for (c, v) in x.iter_mut().enumerate() {
            // SAFETY: i·BLOCK + col + (c+1)·LANES ≤ n·BLOCK ≤ input.len().
            *v = unsafe { s.load_ptr(x_ptr.add(i * BLOCK + col + c * S::LANES)) };
        }
        for (g, row) in acc.iter_mut().enumerate() {
            // SAFETY: g·n + i < JG·n = w.len().
            let wv = s.splat(unsafe { *w_ptr.add(g * n + i) });
            for c in 0..C {
                row[c] = s.fma(wv, x[c], row[c]);
            }
        }
    }
    let out_ptr = output.as_mut_ptr();
    for (g, row) in acc.iter().enumerate() {
        for (c, &z) in row.iter().enumerate() {
            let k = (j0 + g) * BLOCK + col + c * S::LANES;
            // SAFETY: k + LANES ≤ (j0+JG)·BLOCK ≤ output.len().
            unsafe { s.store_ptr(out_ptr.add(k), A::activate(s, z)) };
        }
    }
}

/// The output layer's error: `delta = (y − t)·mask·act'(y)`; returns the block's Σ(y − t)²
/// (padding lanes have mask 0 and contribute nothing).
#[inline(always)]
pub fn output_error<S: Simd>(
    s: S,
    act: Activation,
    y: &[f32],
    targets: &[f32],
    mask: &[f32],
    delta: &mut [f32],
) -> f32 {
    let mut sse = s.splat(0.0);
    let mut col = 0;
    while col < BLOCK {
        let yv = s.load(&y[col..]);
        let e = s.mul(s.sub(yv, s.load(&targets[col..])), s.load(&mask[col..]));
        sse = s.fma(e, e, sse);
        s.store(&mut delta[col..], s.mul(e, derivative(s, act, yv)));
        col += S::LANES;
    }
    s.reduce_sum(sse)
}

/// Adds the weight and bias gradients of one layer over `blocks` consecutive blocks to the
/// per-lane accumulators `lanes` (parameter `p` owns `lanes[p·LANES .. (p+1)·LANES]`). `delta`
/// and `input` hold the blocks one after the other, each unit-major (`units × BLOCK`).
#[inline(always)]
pub fn accumulate_gradient<S: Simd, const JG: usize>(
    s: S,
    shape: &LayerShape,
    blocks: usize,
    delta: &[f32],
    input: &[f32],
    lanes: &mut [f32],
) {
    let rows = ChunkShape {
        blocks,
        outputs: shape.outputs,
        inputs: shape.inputs,
    };
    // The extents of every unchecked access in the tiles, checked once.
    assert!(delta.len() >= blocks * rows.outputs * BLOCK);
    assert!(input.len() >= blocks * rows.inputs * BLOCK);
    assert!(lanes.len() >= (shape.biases + shape.outputs) * S::LANES);
    let mut j = 0;
    while j + JG <= shape.outputs {
        gradient_rows::<S, JG>(s, shape, rows, j, delta, input, lanes);
        j += JG;
    }
    while j < shape.outputs {
        gradient_rows::<S, 1>(s, shape, rows, j, delta, input, lanes);
        j += 1;
    }
    let d_ptr = delta.as_ptr();
    for j in 0..shape.outputs {
        let at = (shape.biases + j) * S::LANES;
        let mut acc = s.load(&lanes[at..]);
        for block in 0..blocks {
            let row = (block * rows.outputs + j) * BLOCK;
            let mut col = 0;
            while col < BLOCK {
                // SAFETY: row + BLOCK ≤ blocks·outputs·BLOCK ≤ delta.len() (checked above).
                acc = s.add(acc, unsafe { s.load_ptr(d_ptr.add(row + col)) });
                col += S::LANES;
            }
        }
        s.store(&mut lanes[at..], acc);
    }
}

/// The shape of a chunk's delta and input buffers.
#[derive(Clone, Copy)]
struct ChunkShape {
    blocks: usize,
    outputs: usize,
    inputs: usize,
}

#[inline(always)]
fn gradient_rows<S: Simd, const JG: usize>(
    s: S,
    shape: &LayerShape,
    rows: ChunkShape,
    j0: usize,
    delta: &[f32],
    input: &[f32],
    lanes: &mut [f32],
) {
    let mut i = 0;
    while i + 4 <= shape.inputs {
        gradient_tile::<S, JG, 4>(s, shape, rows, j0, i, delta, input, lanes);
        i += 4;
    }
    while i < shape.inputs {
        gradient_tile::<S, JG, 1>(s, shape, rows, j0, i, delta, input, lanes);
        i += 1;
    }
}

/// Weights `(j0 .. j0+JG) × (i0 .. i0+IG)`: the accumulators stay in registers over all the
/// chunk's blocks, so each is loaded and stored once per chunk. The caller checked the extents.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gradient_tile<S: Simd, const JG: usize, const IG: usize>(
    s: S,
    shape: &LayerShape,
    rows: ChunkShape,
    j0: usize,
    i0: usize,
    delta: &[f32],
    input: &[f32],
    lanes: &mut [f32],
) {
    let n = shape.inputs;
    let at = |g: usize, h: usize| (shape.weights + (j0 + g) * n + i0 + h) * S::LANES;
    debug_assert!(j0 + JG <= rows.outputs && i0 + IG <= n);
    let lanes_ptr = lanes.as_mut_ptr();
    let mut acc = [[s.splat(0.0); IG]; JG];
    for (g, row) in acc.iter_mut().enumerate() {
        for (h, v) in row.iter_mut().enumerate() {
            // SAFETY: at(g, h) + LANES ≤ (weights + outputs·n)·LANES = biases·LANES ≤ lanes.len().
            *v = unsafe { s.load_ptr(lanes_ptr.add(at(g, h))) };
        }
    }
    let (d_ptr, x_ptr) = (delta.as_ptr(), input.as_ptr());
    for block in 0..rows.blocks {
        let d_row = (block * rows.outputs + j0) * BLOCK;
        let x_row = (block * rows.inputs + i0) * BLOCK;
        let mut col = 0;
        while col < BLOCK {
            let mut d = [s.splat(0.0); JG];
            for (g, v) in d.iter_mut().enumerate() {
                // SAFETY: d_row + (g+1)·BLOCK ≤ blocks·outputs·BLOCK ≤ delta.len().
                *v = unsafe { s.load_ptr(d_ptr.add(d_row + g * BLOCK + col)) };
            }
            let mut x = [s.splat(0.0); IG];
            for (h, v) in x.iter_mut().enumerate() {
                // SAFETY: x_row + (h+1)·BLOCK ≤ blocks·inputs·BLOCK ≤ input.len().
                *v = unsafe { s.load_ptr(x_ptr.add(x_row + h * BLOCK + col)) };
            }
            for g in 0..JG {
                for h in 0..IG {
                    acc[g][h] = s.fma(d[g], x[h], acc[g][h]);
                }
            }
            col += S::LANES;
        }
    }
    for (g, row) in acc.iter().enumerate() {
        for (h, &v) in row.iter().enumerate() {
            // SAFETY: as for the loads above.
            unsafe { s.store_ptr(lanes_ptr.add(at(g, h)), v) };
        }
    }
}

/// The previous layer's deltas: `delta_prev[i] = (Σ_j w_ji · delta[j]) · act'(input[i])`.
#[inline(always)]
pub fn back_propagate<S: Simd, const C: usize>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    input_act: Activation,
    delta: &[f32],
    input: &[f32],
    delta_prev: &mut [f32],
) {
    match input_act {
        Activation::Tanh => {
            back_propagate_with::<S, C, TanhUnit>(s, params, shape, delta, input, delta_prev)
        }
        Activation::Sigmoid => {
            back_propagate_with::<S, C, SigmoidUnit>(s, params, shape, delta, input, delta_prev)
        }
        Activation::Linear => {
            back_propagate_with::<S, C, LinearUnit>(s, params, shape, delta, input, delta_prev)
        }
        Activation::Relu => {
            back_propagate_with::<S, C, ReluUnit>(s, params, shape, delta, input, delta_prev)
        }
    }
}

#[inline(always)]
fn back_propagate_with<S: Simd, const C: usize, A: Unit>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    delta: &[f32],
    input: &[f32],
    delta_prev: &mut [f32],
) {
    let mut col = 0;
    while col < BLOCK {
        let mut i = 0;
        while i + 4 <= shape.inputs {
            back_tile::<S, C, 4, A>(s, params, shape, i, col, delta, input, delta_prev);
            i += 4;
        }
        while i < shape.inputs {
            back_tile::<S, C, 1, A>(s, params, shape, i, col, delta, input, delta_prev);
            i += 1;
        }
        col += C * S::LANES;
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn back_tile<S: Simd, const C: usize, const IG: usize, A: Unit>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    i0: usize,
    col: usize,
    delta: &[f32],
    input: &[f32],
    delta_prev: &mut [f32],
) {
    let n = shape.inputs;
    let w = &params[shape.weights..shape.biases];
    // The extents of every unchecked access below, checked once.
    assert!(col + C * S::LANES <= BLOCK && delta.len() >= shape.outputs * BLOCK);
    assert!(i0 + IG <= n && w.len() >= shape.outputs * n);
    assert!(input.len() >= n * BLOCK && delta_prev.len() >= n * BLOCK);
    let mut acc = [[s.splat(0.0); C]; IG];
    let (d_ptr, w_ptr) = (delta.as_ptr(), w.as_ptr());
    for j in 0..shape.outputs {
        let mut d = [s.splat(0.0); C];
        for (c, v) in d.iter_mut().enumerate() {
            // SAFETY: j·BLOCK + col + (c+1)·LANES ≤ outputs·BLOCK ≤ delta.len().
            *v = unsafe { s.load_ptr(d_ptr.add(j * BLOCK + col + c * S::LANES)) };
        }
        for (h, row) in acc.iter_mut().enumerate() {
            // SAFETY: j·n + i0 + h < outputs·n ≤ w.len().
            let wv = s.splat(unsafe { *w_ptr.add(j * n + i0 + h) });
            for c in 0..C {
                row[c] = s.fma(wv, d[c], row[c]);
            }
        }
    }
    let (x_ptr, out_ptr) = (input.as_ptr(), delta_prev.as_mut_ptr());
    for (h, row) in acc.iter().enumerate() {
        for (c, &v) in row.iter().enumerate() {
            let k = (i0 + h) * BLOCK + col + c * S::LANES;
            // SAFETY: k + LANES ≤ (i0+IG)·BLOCK ≤ n·BLOCK ≤ both lengths (checked above).
            unsafe {
                let x = s.load_ptr(x_ptr.add(k));
                s.store_ptr(out_ptr.add(k), s.mul(v, A::derivative(s, x)));
            }
        }
    }
}

/// Units `j0 .. j0 + JG` of a dense layer over rows of `width` lanes (`width` a multiple of
/// `LANES`): `output[j] = act(b_j + Σ_i w_ji · input[i])`. The decision path's layer, where
/// the lanes are the actions of one state.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub fn dense_tile<S: Simd, const JG: usize>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    act: Activation,
    j0: usize,
    width: usize,
    input: &[f32],
    output: &mut [f32],
) {
    let n = shape.inputs;
    let w = &params[shape.weights + j0 * n..shape.weights + (j0 + JG) * n];
    let bias = &params[shape.biases + j0..shape.biases + j0 + JG];
    let mut col = 0;
    while col < width {
        let mut acc = [s.splat(0.0); JG];
        for (g, a) in acc.iter_mut().enumerate() {
            *a = s.splat(bias[g]);
        }
        for i in 0..n {
            let x = s.load(&input[i * width + col..]);
            for (g, a) in acc.iter_mut().enumerate() {
                *a = s.fma(s.splat(w[g * n + i]), x, *a);
            }
        }
        for (g, &a) in acc.iter().enumerate() {
            s.store(&mut output[(j0 + g) * width + col..], activate(s, act, a));
        }
        col += S::LANES;
    }
}
