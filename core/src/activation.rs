//! Unit activation functions of the MLP.

use serde::{Deserialize, Serialize};

/// The activation of one layer's units.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `tanh(x)`, the hidden-unit default.
    Tanh,
    /// `1 / (1 + e^-x)`, output in (0, 1).
    Sigmoid,
    /// `x`.
    Linear,
    /// `max(x, 0)`, the rectifier of wide networks (NFQ2.0's hidden units).
    Relu,
}

/// Logits are clipped to this magnitude before the sigmoid: beyond it the output is
/// within 1e-13 of 0 or 1 anyway, and an unclipped saturating float32 sigmoid produces
/// denormal numbers that make fits several times slower.
pub const SIGMOID_LOGIT_CLIP: f32 = 30.0;

impl Activation {
    /// The activation of `x`.
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Tanh => x.tanh(),
            Activation::Sigmoid => {
                let x = x.clamp(-SIGMOID_LOGIT_CLIP, SIGMOID_LOGIT_CLIP);
                1.0 / (1.0 + (-x).exp())
            }
            Activation::Linear => x,
            Activation::Relu => x.max(0.0),
        }
    }

    /// The derivative, written in terms of the unit's output `y = apply(x)` (for the rectifier:
    /// 1 where the unit is active, 0 where it is not, including at 0).
    #[inline(always)]
    pub fn derivative_from_output(self, y: f32) -> f32 {
        match self {
            Activation::Tanh => 1.0 - y * y,
            Activation::Sigmoid => y * (1.0 - y),
            Activation::Linear => 1.0,
            Activation::Relu => f32::from(y > 0.0),
        }
    }

    /// The f64 activation, for the reference implementation.
    pub fn apply_f64(self, x: f64) -> f64 {
        match self {
            Activation::Tanh => x.tanh(),
            Activation::Sigmoid => {
                let x = x.clamp(-SIGMOID_LOGIT_CLIP as f64, SIGMOID_LOGIT_CLIP as f64);
                1.0 / (1.0 + (-x).exp())
            }
            Activation::Linear => x,
            Activation::Relu => x.max(0.0),
        }
    }

    /// The f64 derivative in terms of the output, for the reference implementation.
    pub fn derivative_from_output_f64(self, y: f64) -> f64 {
        match self {
            Activation::Tanh => 1.0 - y * y,
            Activation::Sigmoid => y * (1.0 - y),
            Activation::Linear => 1.0,
            Activation::Relu => f64::from(u8::from(y > 0.0)),
        }
    }

    /// The name used in task specs and policy documents.
    pub fn name(self) -> &'static str {
        match self {
            Activation::Tanh => "tanh",
            Activation::Sigmoid => "sigmoid",
            Activation::Linear => "linear",
            Activation::Relu => "relu",
        }
    }

    /// The output range `(low, high)` of the unit, `None` when unbounded.
    pub fn range(self) -> Option<(f32, f32)> {
        match self {
            Activation::Tanh => Some((-1.0, 1.0)),
            Activation::Sigmoid => Some((0.0, 1.0)),
            Activation::Linear | Activation::Relu => None,
        }
    }
}
