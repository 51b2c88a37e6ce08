//! The per-block layer routines, generic over the vector instruction set.
//!
//! A block holds [`BLOCK`] patterns; every activation row is unit-major (`units × BLOCK`, the
//! pattern index fastest), so one vector holds one unit for [`Simd::LANES`] patterns. The loops
//! are register-tiled: a forward tile keeps `JG` units × `C` vectors of accumulators in
//! registers while it streams the inputs, so every loaded input vector feeds `JG` fused
//! multiply-adds, and the activation is applied before the tile is stored. Weight gradients
//! are accumulated per lane (one vector per parameter, reduced once per epoch), which avoids a
//! horizontal sum per parameter per block.
//!
//! No closures here (`array::from_fn` and friends): a closure is a function of its own without
//! the caller's `#[target_feature]`s, so the intrinsics inside it would not be inlined.

use super::BLOCK;
use super::simd::{Simd, sigmoid, tanh};
use crate::activation::Activation;
use crate::mlp::LayerShape;

/// The activation applied to a vector of pre-activations.
#[inline(always)]
pub fn activate<S: Simd>(s: S, act: Activation, z: S::V) -> S::V {
    match act {
        Activation::Tanh => tanh(s, z),
        Activation::Sigmoid => sigmoid(s, z),
        Activation::Linear => z,
    }
}

/// The activation's derivative, from the unit's output `y`.
#[inline(always)]
pub fn derivative<S: Simd>(s: S, act: Activation, y: S::V) -> S::V {
    let one = s.splat(1.0);
    match act {
        Activation::Tanh => s.sub(one, s.mul(y, y)),
        Activation::Sigmoid => s.mul(y, s.sub(one, y)),
        Activation::Linear => one,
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
    let mut col = 0;
    while col < BLOCK {
        let mut j = 0;
        while j + 4 <= shape.outputs {
            forward_tile::<S, C, 4>(s, params, shape, act, j, col, input, output);
            j += 4;
        }
        while j < shape.outputs {
            forward_tile::<S, C, 1>(s, params, shape, act, j, col, input, output);
            j += 1;
        }
        col += C * S::LANES;
    }
}

/// Units `j0 .. j0 + JG`, patterns `col .. col + C·LANES` of one block.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn forward_tile<S: Simd, const C: usize, const JG: usize>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    act: Activation,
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
    for (g, row) in acc.iter().enumerate() {
        let out = &mut output[(j0 + g) * BLOCK + col..];
        for (c, &z) in row.iter().enumerate() {
            s.store(&mut out[c * S::LANES..], activate(s, act, z));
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

/// Adds this block's weight and bias gradients of one layer to the per-lane accumulators
/// `lanes` (parameter `p` owns `lanes[p·LANES .. (p+1)·LANES]`).
#[inline(always)]
pub fn accumulate_gradient<S: Simd, const JG: usize>(
    s: S,
    shape: &LayerShape,
    delta: &[f32],
    input: &[f32],
    lanes: &mut [f32],
) {
    let mut j = 0;
    while j + JG <= shape.outputs {
        gradient_rows::<S, JG>(s, shape, j, delta, input, lanes);
        j += JG;
    }
    while j < shape.outputs {
        gradient_rows::<S, 1>(s, shape, j, delta, input, lanes);
        j += 1;
    }
    for j in 0..shape.outputs {
        let at = (shape.biases + j) * S::LANES;
        let mut acc = s.load(&lanes[at..]);
        let mut col = 0;
        while col < BLOCK {
            acc = s.add(acc, s.load(&delta[j * BLOCK + col..]));
            col += S::LANES;
        }
        s.store(&mut lanes[at..], acc);
    }
}

#[inline(always)]
fn gradient_rows<S: Simd, const JG: usize>(
    s: S,
    shape: &LayerShape,
    j0: usize,
    delta: &[f32],
    input: &[f32],
    lanes: &mut [f32],
) {
    let mut i = 0;
    while i + 4 <= shape.inputs {
        gradient_tile::<S, JG, 4>(s, shape, j0, i, delta, input, lanes);
        i += 4;
    }
    while i < shape.inputs {
        gradient_tile::<S, JG, 1>(s, shape, j0, i, delta, input, lanes);
        i += 1;
    }
}

/// Weights `(j0 .. j0+JG) × (i0 .. i0+IG)`: the accumulators stay in registers for the whole
/// block, so each is loaded and stored once per block.
#[inline(always)]
fn gradient_tile<S: Simd, const JG: usize, const IG: usize>(
    s: S,
    shape: &LayerShape,
    j0: usize,
    i0: usize,
    delta: &[f32],
    input: &[f32],
    lanes: &mut [f32],
) {
    let n = shape.inputs;
    let at = |g: usize, h: usize| (shape.weights + (j0 + g) * n + i0 + h) * S::LANES;
    // The extents of every unchecked access below, checked once.
    assert!(delta.len() >= (j0 + JG) * BLOCK && input.len() >= (i0 + IG) * BLOCK);
    assert!(i0 + IG <= n && lanes.len() >= at(JG - 1, IG - 1) + S::LANES);
    let mut acc = [[s.splat(0.0); IG]; JG];
    for (g, row) in acc.iter_mut().enumerate() {
        for (h, v) in row.iter_mut().enumerate() {
            *v = s.load(&lanes[at(g, h)..]);
        }
    }
    let (d_ptr, x_ptr) = (delta.as_ptr(), input.as_ptr());
    let mut col = 0;
    while col < BLOCK {
        let mut d = [s.splat(0.0); JG];
        for (g, v) in d.iter_mut().enumerate() {
            // SAFETY: (j0+g)·BLOCK + col + LANES ≤ (j0+JG)·BLOCK ≤ delta.len().
            *v = unsafe { s.load_ptr(d_ptr.add((j0 + g) * BLOCK + col)) };
        }
        let mut x = [s.splat(0.0); IG];
        for (h, v) in x.iter_mut().enumerate() {
            // SAFETY: (i0+h)·BLOCK + col + LANES ≤ (i0+IG)·BLOCK ≤ input.len().
            *v = unsafe { s.load_ptr(x_ptr.add((i0 + h) * BLOCK + col)) };
        }
        for g in 0..JG {
            for h in 0..IG {
                acc[g][h] = s.fma(d[g], x[h], acc[g][h]);
            }
        }
        col += S::LANES;
    }
    for (g, row) in acc.iter().enumerate() {
        for (h, &v) in row.iter().enumerate() {
            s.store(&mut lanes[at(g, h)..], v);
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
    let mut col = 0;
    while col < BLOCK {
        let mut i = 0;
        while i + 4 <= shape.inputs {
            back_tile::<S, C, 4>(
                s, params, shape, input_act, i, col, delta, input, delta_prev,
            );
            i += 4;
        }
        while i < shape.inputs {
            back_tile::<S, C, 1>(
                s, params, shape, input_act, i, col, delta, input, delta_prev,
            );
            i += 1;
        }
        col += C * S::LANES;
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn back_tile<S: Simd, const C: usize, const IG: usize>(
    s: S,
    params: &[f32],
    shape: &LayerShape,
    input_act: Activation,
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
    for (h, row) in acc.iter().enumerate() {
        let at = (i0 + h) * BLOCK + col;
        for (c, &v) in row.iter().enumerate() {
            let k = at + c * S::LANES;
            let x = s.load(&input[k..]);
            s.store(&mut delta_prev[k..], s.mul(v, derivative(s, input_act, x)));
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
