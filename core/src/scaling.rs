//! Input scaling: every network input mapped from its expected range to [−1, 1].

use serde::{Deserialize, Serialize};

/// `x' = (x − offset) · scale` per input, for the state followed by the action features.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputScaling {
    /// Subtracted from each input.
    pub offset: Vec<f32>,
    /// Then multiplied into each input.
    pub scale: Vec<f32>,
}

impl InputScaling {
    /// The scaling of inputs expected in these `(low, high)` ranges, in input order: each range
    /// maps to [−1, 1]; an empty range (`high <= low`, e.g. a feature constant over the action
    /// set) is only shifted. [`crate::TaskSpec::input_scaling`] gives a spec's.
    pub fn from_ranges(ranges: impl IntoIterator<Item = (f32, f32)>) -> Self {
        let (offset, scale) = ranges
            .into_iter()
            .map(|(low, high)| {
                if high > low {
                    (0.5 * (low + high), 2.0 / (high - low))
                } else {
                    (low, 1.0)
                }
            })
            .unzip();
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
    use crate::presets;

    #[test]
    fn bounds_map_to_minus_one_and_one() {
        let spec = presets::rotate();
        let s = spec.input_scaling();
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
