"""Many estimates of one sign's position, one position: a robust weighted mean.

Each estimate carries its expected error sigma (m): the localizer's error table for a drive's
observation, the map's own for the position build-map gave. Weights are 1/sigma^2 (the mean that
is best for independent errors of those sizes), times Huber's weight, so that one estimate far
off (a sign seen behind a truck, a misplaced track) pulls by a bounded amount instead of its full
distance. Neither scikit-learn's HuberRegressor nor statsmodels' RLM takes per-sample scales for
a location in 3D, and the estimator is ten lines, so it is written here.
"""

import numpy as np

HUBER_K = 2.0     # residuals beyond 2 sigma are down-weighted (95 % of a Gaussian stays at full weight)


def robust_mean(xyz, sigma, iterations=10, k=HUBER_K):
    """The Huber-weighted mean of points ``xyz`` (n, 3) with expected errors ``sigma`` (n,), metres.

    Returns (mean (3,), its expected error (m), the weights (n,), summing to 1)."""
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    sigma = np.maximum(np.asarray(sigma, float).reshape(-1), 1e-3)
    base = 1.0 / sigma ** 2
    w = base.copy()
    mean = (w[:, None] * xyz).sum(0) / w.sum()
    for _ in range(iterations):
        r = np.linalg.norm(xyz - mean, axis=1) / sigma
        h = np.where(r <= k, 1.0, k / np.maximum(r, 1e-9))
        w = base * h
        new = (w[:, None] * xyz).sum(0) / w.sum()
        if np.linalg.norm(new - mean) < 1e-4:
            mean = new
            break
        mean = new
    # a weighted mean of independent estimates has the error 1 / sqrt(sum of their weights); a down-weighted
    # estimate adds only the information its weight gives it
    return mean, float(1.0 / np.sqrt(w.sum())), w / w.sum()
