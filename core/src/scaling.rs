//! Input scaling: every network input mapped from its expected range to [−1, 1].

use serde::{Deserialize, Serialize};

use crate::spec::TaskSpec;

/// `x' = (x − offset) · scale` per input, for the state followed by the action features.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputScaling {
    /// Subtracted from each input.
    pub offset: Vec<f32>,
    /// Then multiplied into each input.
    pub scale: Vec<f32>,
}

impl InputScaling {
    /// The scaling of a spec: state dimensions from their bounds, action features from the
    /// range they span over the action set (a feature constant over the set is only shifted).
    pub fn for_spec(spec: &TaskSpec) -> Self {
        let mut offset = Vec::with_capacity(spec.input_dim());
        let mut scale = Vec::with_capacity(spec.input_dim());
        let mut push = |low: f32, high: f32| {
            if high > low {
                offset.push(0.5 * (low + high));
                scale.push(2.0 / (high - low));
            } else {
                offset.push(low);
                scale.push(1.0);
            }
        };
        for b in &spec.state_bounds {
            push(b.low, b.high);
        }
        for f in 0..spec.action_dim() {
            let values = spec.actions.iter().map(|a| a[f]);
            let low = values.clone().fold(f32::INFINITY, f32::min);
            let high = values.fold(f32::NEG_INFINITY, f32::max);
            push(low, high);
        }
        Self { offset, scale }
    }

    /// The number of inputs.
    pub fn len(&self) -> usize {
        self.offset.len()
    }

    /// Whether there are no inputs.
    pub fn is_empty(&self) -> bool {
        self.offset.is_empty()
    }

    /// Writes the scaled network input for `state` and the action `features` into `out`.
    #[inline]
    pub fn write(&self, state: &[f32], features: &[f32], out: &mut [f32]) {
        let raw = state.iter().chain(features);
        for (((o, x), off), s) in out.iter_mut().zip(raw).zip(&self.offset).zip(&self.scale) {
            *o = (x - off) * s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::presets;

    #[test]
    fn bounds_map_to_minus_one_and_one() {
        let spec = presets::rotate();
        let s = InputScaling::for_spec(&spec);
        let mut out = [0.0; 3];
        s.write(&[0.0, -2.0 * std::f32::consts::PI], &[0.0], &mut out);
        assert!(out.iter().all(|v| (v + 1.0).abs() < 1e-6), "{out:?}");
        s.write(
            &[std::f32::consts::PI, 2.0 * std::f32::consts::PI],
            &[std::f32::consts::PI],
            &mut out,
        );
        assert!(out.iter().all(|v| (v - 1.0).abs() < 1e-6), "{out:?}");
    }
}
