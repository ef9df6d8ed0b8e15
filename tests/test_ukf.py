import numpy as np
import pytest

from scipy.optimize import minimize_scalar

from lucidgames.services.estimation.ukf import (BOX_SHARE_MIN, UKFOptions, angle_residual, beyond_reach, linearized_update,
                                               measurement_update, sigma_points, sigma_points_in_box)
from tests import tolerances as tol


def test_sigma_points_reproduce_mean_and_covariance():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    cov = A @ A.T + np.eye(5)
    mean = rng.normal(size=5)
    for opts in (UKFOptions(), UKFOptions(alpha=0.5, beta=2.0, kappa=1.0)):
        sp = sigma_points(mean, cov, opts)
        assert sp.points.shape == (11, 5)
        np.testing.assert_allclose(sp.wm @ sp.points, mean, atol=1e-12)
        d = sp.points - mean
        np.testing.assert_allclose((sp.wc[:, None] * d).T @ d - (1 - opts.alpha**2 + opts.beta) * np.outer(d[0], d[0]),
                                   cov, atol=1e-10)


def test_sigma_points_kept_in_a_box_still_reproduce_mean_and_covariance_and_stay_inside():
    """A prior like the estimator's (speed 20 +- 5, lane 0 +- 3.6 between +-4.3, aggressiveness
    1.5 +- 1 above 0.05): the usual points leave the box; the kept ones do not, and their
    weighted moments are the mean and covariance still. Far from the bounds they are the usual
    points. A linear measurement updates exactly as the Kalman filter does."""
    rng = np.random.default_rng(3)
    mean = np.array([20.0, 0.0, 1.5, 22.0, 1.0, 2.0])
    A = rng.normal(scale=0.3, size=(6, 6))
    cov = np.diag([5.0, 3.6, 1.0, 5.0, 3.6, 1.0]) ** 2 + A @ A.T
    lo, hi = np.tile([0.0, -4.3, 0.05], 2), np.tile([45.0, 4.3, 20.0], 2)
    for opts in (UKFOptions(), UKFOptions(alpha=0.5)):
        usual, kept = sigma_points(mean, cov, opts), sigma_points_in_box(mean, cov, opts, lo, hi)
        assert opts.alpha < 1 or np.any((usual.points < lo) | (usual.points > hi))
        assert np.all((kept.points >= lo - 1e-9) & (kept.points <= hi + 1e-9))
        np.testing.assert_allclose(kept.wm @ kept.points, mean, atol=1e-10)
        d = kept.points - mean
        np.testing.assert_allclose((kept.wc[:, None] * d).T @ d, cov, atol=1e-9)
        assert kept.wm.sum() == pytest.approx(1.0)
        far = sigma_points_in_box(mean, cov, opts, lo - 1e3, hi + 1e3)
        np.testing.assert_allclose(far.points, usual.points)
        np.testing.assert_allclose(far.wm, usual.wm)
        np.testing.assert_allclose(far.wc, usual.wc)
    # a mean on a bound: its pairs come in no nearer than BOX_SHARE_MIN, and the moments hold
    on = sigma_points_in_box(np.array([20.0, 4.3, 0.05, 22.0, 1.0, 2.0]), cov, UKFOptions(), lo, hi)
    steps = np.linalg.norm(on.points[1:7] - on.points[0], axis=1)
    full = np.linalg.norm(sigma_points(mean, cov, UKFOptions()).points[1:7] - mean, axis=1)
    assert np.all(steps >= BOX_SHARE_MIN * full - 1e-9)
    H = rng.normal(size=(4, 6))
    R = 0.1 * np.eye(4)
    z = rng.normal(size=4)
    upd = measurement_update(on, on.points @ H.T, z, R)
    K = cov @ H.T @ np.linalg.inv(H @ cov @ H.T + R)
    np.testing.assert_allclose(upd.mean, on.points[0] + K @ (z - H @ on.points[0]), atol=tol.KF_MATCH)
    np.testing.assert_allclose(upd.cov, cov - K @ H @ cov, atol=tol.KF_MATCH)


def test_a_spread_per_direction_keeps_the_moments_and_is_the_usual_one_when_all_are_alike():
    """alphas (q,): direction i's pair sits alpha_i sqrt(q + kappa) of its Cholesky column out,
    weighted 1 / (2 alpha_i^2 (q + kappa)); the weighted mean and covariance are exact, inside a
    box too, and equal alphas give Wan & van der Merwe's points and weights."""
    rng = np.random.default_rng(4)
    q = 6
    A = rng.normal(size=(q, q))
    cov = A @ A.T + np.eye(q)
    mean = rng.normal(size=q)
    opts = UKFOptions(alpha=0.5, kappa=0.5)
    same = sigma_points(mean, cov, opts, np.full(q, 0.5))
    usual = sigma_points(mean, cov, opts)
    for a, b in ((same.points, usual.points), (same.wm, usual.wm), (same.wc, usual.wc)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    alphas = np.array([1.0, 0.3, 0.3, 1.0, 0.3, 0.3])
    sp = sigma_points(mean, cov, opts, alphas)
    L = np.linalg.cholesky(cov)
    np.testing.assert_allclose(sp.points[1:q + 1] - mean, (L * alphas * np.sqrt(q + opts.kappa)).T, atol=1e-12)
    lo, hi = mean - 0.5, mean + 0.5
    for pts in (sp, sigma_points_in_box(mean, cov, opts, lo, hi, alphas)):
        np.testing.assert_allclose(pts.wm @ pts.points, mean, atol=1e-10)
        d = pts.points - mean
        np.testing.assert_allclose((pts.wc[:, None] * d).T @ d, cov, atol=1e-9)
    for bad in (np.ones(q - 1), np.r_[np.ones(q - 1), 0.0], np.r_[np.ones(q - 1), np.nan]):
        with pytest.raises(ValueError, match="alphas"):
            sigma_points(mean, cov, opts, bad)


@pytest.mark.parametrize("opts,alphas", [(UKFOptions(alpha=0.7, beta=2.0, kappa=0.5), None), (UKFOptions(alpha=0.3), None),
                                         (UKFOptions(alpha=1.0), None), (UKFOptions(), (1.0, 0.3, 0.3, 0.6))])
def test_ukf_equals_kalman_filter_on_a_linear_gaussian_model(opts, alphas):
    """Random-walk parameters, linear measurements: the unscented update is exact, whatever
    the spread (alpha 0.3 gives the central point a negative weight), one spread per direction
    too."""
    rng = np.random.default_rng(1)
    q, m = 4, 6
    H = rng.normal(size=(m, q))
    Q = 0.01 * np.eye(q)
    R = np.diag(rng.uniform(0.05, 0.2, m))
    theta = rng.normal(size=q)
    mu_u = mu_k = np.zeros(q)
    S_u = S_k = 4.0 * np.eye(q)
    for _ in range(25):
        theta = theta + rng.multivariate_normal(np.zeros(q), Q)
        z = H @ theta + rng.multivariate_normal(np.zeros(m), R)
        # Kalman filter
        Sp = S_k + Q
        K = Sp @ H.T @ np.linalg.inv(H @ Sp @ H.T + R)
        mu_k = mu_k + K @ (z - H @ mu_k)
        S_k = (np.eye(q) - K @ H) @ Sp
        # UKF with the measurement function evaluated on the sigma points
        sp = sigma_points(mu_u, S_u + Q, opts, alphas)
        upd = measurement_update(sp, sp.points @ H.T, z, R)
        mu_u, S_u = upd.mean, upd.cov
        np.testing.assert_allclose(mu_u, mu_k, atol=tol.KF_MATCH)
        np.testing.assert_allclose(S_u, S_k, atol=tol.KF_MATCH)


def test_angle_residual_wraps_headings():
    res = angle_residual(np.array([1]))
    d = res(np.array([[0.0, np.pi - 0.1]]), np.array([[0.0, -np.pi + 0.1]]))
    np.testing.assert_allclose(d, [[0.0, -0.2]], atol=1e-12)


def test_heading_measurement_across_the_wrap_updates_like_a_small_residual():
    """A heading observed at -pi+0.01 when predicted at pi-0.01 is a 0.02 rad residual."""
    res = angle_residual(np.array([0]))
    mean, cov = np.array([0.0]), np.array([[1.0]])
    sp = sigma_points(mean, cov, UKFOptions())
    chi = (np.pi - 0.01 + 0.01 * sp.points) % (2 * np.pi)  # near +pi, some wrapped
    upd = measurement_update(sp, chi, np.array([-np.pi + 0.01]), np.array([[1e-4]]), res)
    assert abs(upd.mean[0]) < 5.0  # a 2 pi jump would send the estimate hundreds of units away
    assert upd.mean[0] > 0.5  # it moved the right way: a larger heading explains the observation


def _h(theta):
    """A nonlinear measurement (P, 3) of parameters (P, 2), like a control that saturates."""
    return np.stack([np.tanh(theta[:, 0]) + 0.3 * theta[:, 1], theta[:, 0] * theta[:, 1], np.sin(theta[:, 1])], 1)


@pytest.mark.parametrize("opts", [UKFOptions(alpha=0.3), UKFOptions(alpha=1.0)])
def test_the_update_linearised_about_the_prior_itself_is_the_unscented_update(opts):
    mean, cov = np.array([0.4, -0.2]), np.array([[0.5, 0.1], [0.1, 0.3]])
    z, R = np.array([0.9, 0.1, -0.1]), np.diag([0.01, 0.02, 0.01])
    sp = sigma_points_in_box(mean, cov, opts, np.array([-0.5, -1.0]), np.array([2.0, 1.0]))
    a, b = measurement_update(sp, _h(sp.points), z, R), linearized_update(mean, cov, sp, _h(sp.points), z, R)
    for x, y in ((a.mean, b.mean), (a.cov, b.cov), (a.predicted, b.predicted), (a.innovation_cov, b.innovation_cov)):
        np.testing.assert_allclose(y, x, atol=tol.KF_MATCH)


def test_on_a_linear_model_the_update_linearised_about_any_density_is_the_kalman_update():
    rng = np.random.default_rng(3)
    q, m = 3, 5
    H, c = rng.normal(size=(m, q)), rng.normal(size=m)
    mean, cov = rng.normal(size=q), np.diag([2.0, 1.0, 0.5])
    R = np.diag(rng.uniform(0.05, 0.2, m))
    z = H @ rng.normal(size=q) + c
    K = cov @ H.T @ np.linalg.inv(H @ cov @ H.T + R)
    for centre, spread in ((mean + 3.0, 0.1), (mean - 1.0, 2.0)):
        sp = sigma_points(centre, spread * np.eye(q), UKFOptions(alpha=0.3))
        upd = linearized_update(mean, cov, sp, sp.points @ H.T + c, z, R)
        np.testing.assert_allclose(upd.mean, mean + K @ (z - H @ mean - c), atol=tol.KF_MATCH)
        np.testing.assert_allclose(upd.cov, (np.eye(q) - K @ H) @ cov, atol=tol.KF_MATCH)


def test_relinearised_about_its_own_posterior_the_update_reaches_the_posterior_mode():
    """A scalar parameter seen through a saturating measurement, the prior's mean far from the
    truth: one unscented update regresses over points near the prior and falls short; the update
    relinearised about its own posterior converges to the mode, found here by a direct
    minimisation of the negative log posterior."""
    h = lambda th: np.tanh(th - 1.0)  # noqa: E731
    mean, cov, z, r = np.array([0.0]), np.array([[4.0]]), np.array([np.tanh(1.5)]), 1e-4
    mode = minimize_scalar(lambda t: t * t / (2 * cov[0, 0]) + (z[0] - h(t)) ** 2 / (2 * r), bounds=(-5, 8),
                           method="bounded", options={"xatol": 1e-10}).x
    opts = UKFOptions(alpha=0.05)
    sp = sigma_points(mean, cov, opts)
    first = measurement_update(sp, h(sp.points), z, np.array([[r]]))
    m, P = first.mean, first.cov
    for _ in range(30):
        sp = sigma_points(m, P, opts)
        nxt = linearized_update(mean, cov, sp, h(sp.points), z, np.array([[r]]))
        m, P = nxt.mean, nxt.cov
    assert abs(first.mean[0] - mode) > 0.5  # the single update is far off
    # the regression's mean is the unscented one, E h = h + h'' P / 2 to second order, so the
    # fixed point sits off the mode by about h'' P / (2 h'); twice that is the tolerance
    t = m[0] - 1.0
    d1, d2 = 1.0 - np.tanh(t) ** 2, -2.0 * np.tanh(t) * (1.0 - np.tanh(t) ** 2)
    assert abs(m[0] - mode) < 2.0 * abs(d2 * P[0, 0] / (2.0 * d1)) + 1e-9, (m, mode)


def test_a_mean_is_beyond_the_reach_of_sigma_points_past_the_nearest_of_them():
    mean, cov = np.zeros(2), np.diag([4.0, 1.0])
    sp = sigma_points(mean, cov, UKFOptions(alpha=0.3))  # points 0.3 sqrt(2) = 0.42 standard deviations out
    assert not beyond_reach(sp, np.array([0.8, 0.0]))  # 0.4 of a standard deviation along the first
    assert beyond_reach(sp, np.array([0.0, 0.45]))
    assert not beyond_reach(sigma_points(mean, cov, UKFOptions(alpha=1.0)), np.array([0.0, 1.4]))
