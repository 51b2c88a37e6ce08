//! `V(s) = min_a Q̂(s, a)` for a block of states, sharing the state's part of the first layer.
//!
//! The first layer's pre-activation splits as `W_s·s + (W_a·a + b)`: the state product is
//! computed once per state and the action term once per action for the whole batch, so each
//! extra action costs only the layers above the first.

use super::BLOCK;
use super::layers::{activate, forward};
use super::simd::Simd;
use super::{Net, Workspace};

/// Returns `min_a` of the network output over the actions (one value per block lane), kept in
/// the workspace.
///
/// `states` is the block's state inputs (`state_dim × BLOCK`); `action_terms[a·h + j]` is
/// `b_j + Σ_f w_j,(state_dim+f) · action_a[f]` for the first layer's `h` units.
#[inline(always)]
pub fn min_over_actions<'w, S: Simd, const C: usize>(
    s: S,
    net: &Net,
    params: &[f32],
    state_dim: usize,
    states: &[f32],
    action_terms: &[f32],
    ws: &'w mut Workspace,
) -> &'w [f32] {
    let first = &net.shapes[0];
    let (units, stride) = (first.outputs, first.inputs);
    let w = &params[first.weights..first.biases];
    // The state product W_s·s and the running minimum, kept in the first layer's delta buffer
    // (unused in a forward pass; it holds a chunk of blocks, so at least units + 1 rows).
    let (product, out) = ws.deltas[0].split_at_mut(units * BLOCK);
    let out = &mut out[..BLOCK];
    // The extents of the unchecked loads below, checked once.
    assert!(states.len() >= state_dim * BLOCK && state_dim <= stride);
    assert!(C * S::LANES <= BLOCK && BLOCK.is_multiple_of(C * S::LANES));
    let x_ptr = states.as_ptr();
    let mut col = 0;
    while col < BLOCK {
        for j in 0..units {
            let mut acc = [s.splat(0.0); C];
            for i in 0..state_dim {
                let wv = s.splat(w[j * stride + i]);
                for (c, a) in acc.iter_mut().enumerate() {
                    // SAFETY: i·BLOCK + col + (c+1)·LANES ≤ state_dim·BLOCK ≤ states.len().
                    let x = unsafe { s.load_ptr(x_ptr.add(i * BLOCK + col + c * S::LANES)) };
                    *a = s.fma(wv, x, *a);
                }
            }
            for (c, &a) in acc.iter().enumerate() {
                s.store(&mut product[j * BLOCK + col + c * S::LANES..], a);
            }
        }
        col += C * S::LANES;
    }
    let last = net.shapes.len() - 1;
    let mut col = 0;
    while col < BLOCK {
        s.store(&mut out[col..], s.splat(f32::INFINITY));
        col += S::LANES;
    }
    for terms in action_terms.chunks_exact(units) {
        let hidden = &mut ws.outputs[0];
        assert!(product.len() >= units * BLOCK && hidden.len() >= units * BLOCK);
        let (p_ptr, h_ptr) = (product.as_ptr(), hidden.as_mut_ptr());
        for (j, &term) in terms.iter().enumerate() {
            let t = s.splat(term);
            let mut col = 0;
            while col < BLOCK {
                let k = j * BLOCK + col;
                // SAFETY: k + LANES ≤ units·BLOCK ≤ the lengths of both buffers (checked above).
                unsafe {
                    let z = s.add(s.load_ptr(p_ptr.add(k)), t);
                    s.store_ptr(h_ptr.add(k), activate(s, net.activations[0], z));
                }
                col += S::LANES;
            }
        }
        for l in 1..net.shapes.len() {
            let (before, rest) = ws.outputs.split_at_mut(l);
            forward::<S, C>(
                s,
                params,
                &net.shapes[l],
                net.activations[l],
                &before[l - 1],
                &mut rest[0],
            );
        }
        let y = &ws.outputs[last];
        let mut col = 0;
        while col < BLOCK {
            let m = s.min(s.load(&out[col..]), s.load(&y[col..]));
            s.store(&mut out[col..], m);
            col += S::LANES;
        }
    }
    out
}
