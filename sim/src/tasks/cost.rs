//! The smooth cost of the paper's Eq. 9.

/// `atanh(√0.95)`: the scale at which the cost reaches 95 % of its base at distance δ.
pub fn atanh_sqrt_095() -> f32 {
    0.95f32.sqrt().atanh()
}

/// Eq. 9: `C · tanh²(|distance| · atanh(√0.95) / δ)`; 0.95·C at distance δ, C far away.
pub fn smooth_cost(distance: f32, base: f32, delta: f32) -> f32 {
    let t = (distance.abs() * atanh_sqrt_095() / delta).tanh();
    base * t * t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cost_is_95_percent_of_the_base_at_delta() {
        assert!((smooth_cost(0.1, 0.01, 0.1) - 0.0095).abs() < 1e-7);
        assert!((smooth_cost(-0.1, 0.01, 0.1) - 0.0095).abs() < 1e-7);
    }

    #[test]
    fn the_cost_is_zero_at_the_target_and_the_base_far_away() {
        assert_eq!(smooth_cost(0.0, 0.01, 0.1), 0.0);
        assert!((smooth_cost(3.0, 0.01, 0.1) - 0.01).abs() < 1e-8);
    }
}
