"""The rational tanh of the kernel (core/src/kernel.rs, `tanh_coefficients`).

Fits tanh(x) = x * P(x^2) / Q(x^2) on [0, CLAMP], P of degree 4, Q of degree 3 with Q(0) = 1,
for the least maximum absolute error: linearised least squares (P - tanh(x)/x * Q), reweighted
towards the worst points (Lawson's iteration), keeping the best fit seen. Then evaluates the fit
in f32 arithmetic over [-12, 12], as the kernel does (clamped, Horner).

    python3 bench/scripts/fit_tanh.py        # needs numpy
"""

import numpy as np

P_DEGREE, Q_DEGREE, CLAMP = 4, 3, 8.0


def fit(iterations=300):
    x = np.linspace(1e-6, CLAMP, 40_000)
    s, g = x * x, np.tanh(x) / x
    columns = np.hstack(
        [
            s[:, None] ** np.arange(P_DEGREE + 1),
            -(g[:, None] * s[:, None] ** np.arange(1, Q_DEGREE + 1)),
        ]
    )
    weights, q_previous, best = np.ones_like(x), np.ones_like(x), None
    for _ in range(iterations):
        scale = np.sqrt(weights) * x / np.abs(q_previous)
        solution, *_ = np.linalg.lstsq(columns * scale[:, None], g * scale, rcond=None)
        p = solution[: P_DEGREE + 1]
        q = np.concatenate([[1.0], solution[P_DEGREE + 1 :]])
        q_previous = np.polyval(q[::-1], s)
        error = np.abs(x * np.polyval(p[::-1], s) / q_previous - np.tanh(x))
        if best is None or error.max() < best[0]:
            best = (error.max(), p.copy(), q.copy())
        weights = weights * (error / error.max() + 1e-3)
        weights /= weights.mean()
    return best


def f32_error(p, q):
    x = np.linspace(-12, 12, 2_000_001).astype(np.float32)
    xc = np.clip(x, np.float32(-CLAMP), np.float32(CLAMP))
    x2 = xc * xc
    pf, qf = p.astype(np.float32), q.astype(np.float32)
    num = pf[-1]
    for a in pf[-2::-1]:
        num = (x2 * num + a).astype(np.float32)
    den = qf[-1]
    for a in qf[-2::-1]:
        den = (x2 * den + a).astype(np.float32)
    y = (xc * num) / den
    return np.abs(y.astype(np.float64) - np.tanh(x.astype(np.float64))).max()


if __name__ == "__main__":
    error, p, q = fit()
    print(f"fit error {error:.3e}, in f32 {f32_error(p, q):.3e}")
    for k, c in enumerate(p):
        print(f"P{k} = {c:.17e}")
    for k, c in enumerate(q[1:], start=1):
        print(f"Q{k} = {c:.17e}")
