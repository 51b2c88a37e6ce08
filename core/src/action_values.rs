//! Q̂(s, a) for every action of one state at once: the decision path of the greedy policy.
//!
//! The actions sit in the vector lanes (8 per vector), so a decision is one pass through the
//! network instead of one per action, and the state's share of the first layer (`W_s·s`) is
//! computed once: each action's share plus the bias (`W_a·a + b`) is fixed for a policy and
//! precomputed. All buffers are owned, so an evaluation allocates nothing. The vector code is
//! compiled for AVX2 + FMA and chosen at run time, with a portable fallback.

use crate::activation::Activation;
use crate::kernel::Isa;
use crate::kernel::simd::{Portable, Simd};
use crate::kernel::{layer_activate as activate, layer_dense_tile as dense_tile};
use crate::mlp::{LayerShape, Mlp, layer_shapes};

/// Actions per vector.
const LANES: usize = 8;

/// A network prepared to evaluate every action of a state in one pass.
#[derive(Clone, Debug)]
pub struct ActionValues {
    params: Vec<f32>,
    shapes: Vec<LayerShape>,
    activations: Vec<Activation>,
    state_dim: usize,
    actions: usize,
    /// Lane groups: `actions` rounded up to whole vectors, divided by [`LANES`].
    groups: usize,
    /// `terms[(j·groups + g)·LANES + lane]`: first-layer unit j's bias plus action share.
    terms: Vec<f32>,
    /// Activations of the current and the next layer, `units × groups × LANES`.
    current: Vec<f32>,
    next: Vec<f32>,
    /// The evaluated values, one per lane.
    q: Vec<f32>,
    avx2: bool,
}

impl ActionValues {
    /// Prepares `network` for states of `state_dim` inputs followed by one of `actions` (each
    /// the already scaled action features, `network inputs − state_dim` values).
    ///
    /// Returns `None` when the rows do not fit the network's input width or there are none.
    pub fn new(network: &Mlp, state_dim: usize, actions: &[Vec<f32>]) -> Option<Self> {
        let inputs = network.input_dim();
        if actions.is_empty()
            || state_dim > inputs
            || actions.iter().any(|a| a.len() != inputs - state_dim)
        {
            return None;
        }
        let shapes = layer_shapes(network.sizes());
        let params = network.params().to_vec();
        let groups = actions.len().div_ceil(LANES);
        let first = shapes[0];
        let mut terms = vec![0.0; first.outputs * groups * LANES];
        for j in 0..first.outputs {
            let row = &params[first.weights + j * inputs..first.weights + (j + 1) * inputs];
            for (a, features) in actions.iter().enumerate() {
                let share: f32 = row[state_dim..]
                    .iter()
                    .zip(features)
                    .map(|(w, x)| w * x)
                    .sum();
                terms[j * groups * LANES + a] = params[first.biases + j] + share;
            }
        }
        let widest = network.widest() * groups * LANES;
        Some(Self {
            params,
            shapes,
            activations: network.activations().to_vec(),
            state_dim,
            actions: actions.len(),
            groups,
            terms,
            current: vec![0.0; widest],
            next: vec![0.0; widest],
            q: vec![0.0; groups * LANES],
            avx2: matches!(Isa::detect(), Isa::Avx2 | Isa::Avx512),
        })
    }

    /// The number of actions.
    pub fn actions(&self) -> usize {
        self.actions
    }

    /// Q̂(state, a) for every action, written to `out` (`state` already scaled; panics unless it
    /// has the state size given to [`ActionValues::new`]).
    pub fn evaluate(&mut self, state: &[f32], out: &mut [f32]) {
        self.run(state);
        let n = self.actions.min(out.len());
        out[..n].copy_from_slice(&self.q[..n]);
    }

    /// The action of least Q̂ (the first on ties; a NaN value is never chosen).
    pub fn argmin(&mut self, state: &[f32]) -> usize {
        self.run(state);
        let mut best = (0, f32::INFINITY);
        for (a, &q) in self.q[..self.actions].iter().enumerate() {
            if q < best.1 {
                best = (a, q);
            }
        }
        best.0
    }

    fn run(&mut self, state: &[f32]) {
        assert_eq!(state.len(), self.state_dim, "state size");
        #[cfg(target_arch = "x86_64")]
        if self.avx2
            && let Some(s) = crate::kernel::simd::Avx2::new()
        {
            // SAFETY: the token proves the CPU has AVX2 and FMA.
            unsafe { run_avx2(s, self, state) };
            return;
        }
        run_generic(Portable, self, state);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2(s: crate::kernel::simd::Avx2, values: &mut ActionValues, state: &[f32]) {
    run_generic(s, values, state);
}

#[inline(always)]
fn run_generic<S: Simd>(s: S, v: &mut ActionValues, state: &[f32]) {
    let width = v.groups * LANES;
    let first = v.shapes[0];
    let inputs = first.inputs;
    // First layer: the state share once per unit, then every action's share in the lanes.
    for j in 0..first.outputs {
        let row = &v.params[first.weights + j * inputs..first.weights + j * inputs + v.state_dim];
        let z: f32 = row.iter().zip(state).map(|(w, x)| w * x).sum();
        let zs = s.splat(z);
        for g in 0..v.groups {
            let at = j * width + g * LANES;
            let pre = s.add(zs, s.load(&v.terms[at..]));
            s.store(&mut v.current[at..], activate(s, v.activations[0], pre));
        }
    }
    for l in 1..v.shapes.len() {
        let shape = v.shapes[l];
        let mut j = 0;
        while j + 4 <= shape.outputs {
            dense_tile::<S, 4>(
                s,
                &v.params,
                &shape,
                v.activations[l],
                j,
                width,
                &v.current,
                &mut v.next,
            );
            j += 4;
        }
        while j < shape.outputs {
            dense_tile::<S, 1>(
                s,
                &v.params,
                &shape,
                v.activations[l],
                j,
                width,
                &v.current,
                &mut v.next,
            );
            j += 1;
        }
        std::mem::swap(&mut v.current, &mut v.next);
    }
    v.q.copy_from_slice(&v.current[..width]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn every_action_matches_the_one_at_a_time_forward_pass() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for (sizes, n_actions) in [
            (vec![8, 20, 20, 1], 6),
            (vec![3, 10, 10, 1], 3),
            (vec![4, 5, 1], 11),
        ] {
            for output in [Activation::Sigmoid, Activation::Linear] {
                let mut acts = vec![Activation::Tanh; sizes.len() - 2];
                acts.push(output);
                let mlp = Mlp::random(sizes.clone(), acts, 1.0, &mut rng);
                let state_dim = sizes[0] - 2.min(sizes[0] - 1);
                let features = sizes[0] - state_dim;
                let actions: Vec<Vec<f32>> = (0..n_actions)
                    .map(|_| (0..features).map(|_| rng.random_range(-1.0..1.0)).collect())
                    .collect();
                let mut values = ActionValues::new(&mlp, state_dim, &actions).unwrap();
                for _ in 0..20 {
                    let state: Vec<f32> = (0..state_dim)
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect();
                    let mut q = vec![0.0; n_actions];
                    values.evaluate(&state, &mut q);
                    let reference: Vec<f32> = actions
                        .iter()
                        .map(|a| mlp.output(&[state.clone(), a.clone()].concat()))
                        .collect();
                    for (a, (fast, slow)) in q.iter().zip(&reference).enumerate() {
                        assert!((fast - slow).abs() < 1e-5, "action {a}: {fast} vs {slow}");
                    }
                    let best = values.argmin(&state);
                    let least = reference.iter().copied().fold(f32::INFINITY, f32::min);
                    assert!(
                        reference[best] <= least + 1e-5,
                        "chose {best} in {reference:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn rows_of_the_wrong_width_are_refused() {
        let mlp = Mlp::zeros(vec![3, 2, 1], vec![Activation::Tanh, Activation::Linear]);
        assert!(ActionValues::new(&mlp, 2, &[vec![0.0, 1.0]]).is_none());
        assert!(ActionValues::new(&mlp, 2, &[]).is_none());
        assert!(ActionValues::new(&mlp, 2, &[vec![0.5]]).is_some());
    }
}
