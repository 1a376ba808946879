"""The thumb solver: kernels against pinocchio, GN against a general least-squares solver."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from retarget import kernels
from retarget.errors import ConfigError
from retarget.leap_model import LeapHandModel
from retarget.thumb_ik import ThumbIK, ThumbIKConfig


@pytest.fixture(scope="module")
def chains(hand: LeapHandModel):
    return hand.finger_chain("thumb"), hand.finger_chain("index")


def _kernel_tip_J(chain, q_motor):
    c = chain.constants
    q_chain = np.empty(4)
    q_chain[chain._perm] = q_motor
    x, J = np.zeros(3), np.zeros((3, 4))
    kernels.chain_tip_jacobian(c.R_fixed, c.t_fixed, c.axes, c.tip_local, q_chain, kernels.workspace(), x, J, True)
    return x, J[:, chain._perm]


def test_kernel_matches_pinocchio_and_finite_differences(chains) -> None:
    rng = np.random.default_rng(0)
    for chain in chains:
        for _ in range(50):
            q = rng.uniform(chain.q_min, chain.q_max)
            x, J = _kernel_tip_J(chain, q)
            ref = chain.tip_and_jacobian(q)
            np.testing.assert_allclose(x, ref.x, atol=1e-12)
            np.testing.assert_allclose(J, ref.J, atol=1e-12)
            h = 1e-6
            J_fd = np.stack(
                [
                    (_kernel_tip_J(chain, q + h * e)[0] - _kernel_tip_J(chain, q - h * e)[0]) / (2 * h)
                    for e in np.eye(4)
                ],
                axis=1,
            )
            np.testing.assert_allclose(J, J_fd, atol=1e-8)


def _objective(chain, q, target, m, x_idx, q_anchor, cfg: ThumbIKConfig, smooth: bool) -> float:
    u = cfg.length_unit_m
    x = chain.tip(q)
    v = x_idx - x
    n = v / np.linalg.norm(v)
    lam_s = cfg.lambda_smooth if smooth else 0.0
    return float(
        ((x - target) / u) @ ((x - target) / u)
        + cfg.lambda_o * (n - m) @ (n - m)
        + lam_s * (q - q_anchor) @ (q - q_anchor)
    )


def _opposition_gradient_check(chain, q, x_idx) -> None:
    """d n / d q = -(1/|v|) P J (the paper's expression) against finite differences."""
    tj = chain.tip_and_jacobian(q)
    v = x_idx - tj.x
    n = v / np.linalg.norm(v)
    P = np.eye(3) - np.outer(n, n)
    analytic = -(P @ tj.J) / np.linalg.norm(v)
    h = 1e-6

    def nvec(qq):
        vv = x_idx - chain.tip(qq)
        return vv / np.linalg.norm(vv)

    fd = np.stack([(nvec(q + h * e) - nvec(q - h * e)) / (2 * h) for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(analytic, fd, atol=1e-7)


@pytest.mark.parametrize("smooth", [True, False])
def test_gn_reaches_the_least_squares_optimum(chains, smooth: bool) -> None:
    thumb, index = chains
    cfg = ThumbIKConfig(max_iters=3000, tol_m=0.0, step_tol_rad=1e-13)
    ik = ThumbIK(thumb, cfg)
    rng = np.random.default_rng(1)
    x_idx = index.tip(np.array([0.0, 0.7, 0.8, 0.5]))
    for _ in range(5):
        q_true = rng.uniform([0.3, 0.0, 0.2, 0.1], [1.3, 0.8, 1.0, 0.9])
        # A slightly inconsistent target (tip moved ~3 mm, direction from another pose) so that all
        # three terms compete (strongly conflicting ones: the next test).
        target = thumb.tip(q_true) + rng.normal(0, 0.002, 3)
        m = x_idx - thumb.tip(q_true + 0.05)
        m /= np.linalg.norm(m)
        q0 = np.clip(q_true + rng.normal(0, 0.1, 4), thumb.q_min, thumb.q_max)
        _opposition_gradient_check(thumb, q0, x_idx)
        sol = ik.solve(target, m, x_idx, q0, smooth=smooth)
        ref = minimize(
            lambda q: _objective(thumb, q, target, m, x_idx, q0, cfg, smooth),
            sol.q,
            method="L-BFGS-B",
            bounds=list(zip(thumb.q_min, thumb.q_max, strict=False)),
            options={"ftol": 1e-15, "gtol": 1e-12},
        )
        f_gn = _objective(thumb, sol.q, target, m, x_idx, q0, cfg, smooth)
        assert f_gn <= ref.fun + 1e-9, (f_gn, ref.fun)
        np.testing.assert_allclose(sol.q, ref.x, atol=2e-4)


def test_out_of_reach_targets_descend_and_settle(chains) -> None:
    """Targets moved 2-4 cm off the thumb's workspace, directions from another pose: a large-residual problem where
    plain Gauss-Newton steps go uphill. Every solve must end no worse than it started, and a warm-started solve
    held on one target (a hand held still) must settle, not cycle (without the step guard the objective rose
    from frame to frame)."""
    thumb, index = chains
    cfg = ThumbIKConfig()
    ik = ThumbIK(thumb, cfg)
    rng = np.random.default_rng(7)
    x_idx = index.tip(np.array([0.0, 0.3, 0.3, 0.2]))
    out_of_reach = 0
    for _ in range(20):
        q_true = rng.uniform(thumb.q_min, thumb.q_max)
        offset = rng.normal(0, 1, 3)
        target = thumb.tip(q_true) + rng.uniform(0.02, 0.04) * offset / np.linalg.norm(offset)
        m = x_idx - thumb.tip(rng.uniform(thumb.q_min, thumb.q_max))
        m /= np.linalg.norm(m)
        q = np.clip(q_true + rng.normal(0, 0.3, 4), thumb.q_min, thumb.q_max)
        for smooth in (True, False):
            sol = ik.solve(target, m, x_idx, q, smooth=smooth)
            f0 = _objective(thumb, q, target, m, x_idx, q, cfg, smooth)
            assert _objective(thumb, sol.q, target, m, x_idx, q, cfg, smooth) <= f0 + 1e-12
        # Held on one target, each warm-started solve lowers F + lambda_s |q - q_prev|^2 from q_prev, so the
        # memoryless objective F can only fall from frame to frame, and the steps die out.
        steps, f_cold = [], [_objective(thumb, q, target, m, x_idx, q, cfg, False)]
        for _frame in range(30):
            q_next = ik.solve(target, m, x_idx, q).q
            steps.append(np.abs(q_next - q).max())
            f_cold.append(_objective(thumb, q_next, target, m, x_idx, q, cfg, False))
            q = q_next
        out_of_reach += ik.stats[1] > 5e-3
        assert (np.diff(f_cold) <= 1e-12).all(), f_cold
        assert max(steps[20:]) < 0.02, steps
    assert out_of_reach >= 8  # the case this is about


def test_early_stop_and_reachable_target(chains) -> None:
    thumb, index = chains
    ik = ThumbIK(thumb)
    x_idx = index.tip(np.array([0.0, 0.7, 0.8, 0.5]))
    q_true = np.array([0.8, 0.3, 0.6, 0.5])
    target = thumb.tip(q_true)
    m = (x_idx - target) / np.linalg.norm(x_idx - target)
    sol = ik.solve(target, m, x_idx, q_true + 0.05)
    assert sol.err_m < 1e-3 and 0 < sol.iters < 40
    assert ik.solve(target, m, x_idx, q_true).iters == 0  # already there: no iteration
    capped = ThumbIK(thumb, ThumbIKConfig(max_iters=2)).solve(target, m, x_idx, q_true + 0.3)
    assert capped.iters == 2


def test_joint_limits_hold(chains) -> None:
    thumb, index = chains
    ik = ThumbIK(thumb)
    far = np.array([0.5, 0.5, 0.5])  # out of reach
    sol = ik.solve(far, np.array([1.0, 0.0, 0.0]), index.tip(np.zeros(4)), np.array([0.5, 0.2, 0.6, 0.3]))
    assert (sol.q >= thumb.q_min).all() and (sol.q <= thumb.q_max).all()


def test_cholesky_against_numpy() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        A = rng.normal(size=(4, 4))
        H = A @ A.T + 0.1 * np.eye(4)
        g = rng.normal(size=4)
        out = np.zeros(4)
        assert kernels._cholesky_solve4(H.copy(), g, out)
        np.testing.assert_allclose(out, np.linalg.solve(H, g), rtol=1e-10, atol=1e-12)
    assert not kernels._cholesky_solve4(-np.eye(4), np.ones(4), np.zeros(4))


@pytest.mark.parametrize(
    "kw",
    [{"step": 0.0}, {"step": 1.5}, {"max_iters": 0}, {"lambda_o": -1.0}, {"mu": float("nan")}, {"length_unit_m": 0.0}],
)
def test_config_errors(kw) -> None:
    with pytest.raises(ConfigError, match="ThumbIKConfig"):
        ThumbIKConfig(**kw)


def test_the_cold_solve_falls_back_to_the_best_of_its_grid(chains) -> None:
    thumb, index = chains
    ik = ThumbIK(thumb)
    assert ik._cold_grid.shape == (1 + 81, 4)
    assert (ik._cold_grid >= thumb.q_min).all() and (ik._cold_grid <= thumb.q_max).all()
    x_idx = index.tip(np.array([0.0, 0.7, 0.8, 0.5]))
    # Reachable: the one cold start is enough and the grid is not searched.
    q_true = np.array([0.8, 0.3, 0.6, 0.5])
    target = thumb.tip(q_true)
    m = (x_idx - target) / np.linalg.norm(x_idx - target)
    ik.solve_cold_into(target, m, x_idx)
    assert ik.stats[1] < 1e-3 and ik.stats[0] <= ik.config.max_iters
    # Out of reach: no start of the grid ends at a lower objective than the one returned.
    far = thumb.tip(q_true) + np.array([0.0, 0.0, -0.06])  # [m] below the palm: 38 mm out of reach
    ik.solve_cold_into(far, m, x_idx)
    q_cold, err_cold = ik.q.copy(), ik.stats[1]
    assert ik.stats[0] > ik.config.max_iters  # the grid was searched
    c = ik.config
    best = (err_cold / c.length_unit_m) ** 2 + c.lambda_o * ik.stats[2] ** 2
    best += c.cold_rest_weight * float(np.sum((q_cold - ik.cold_start) ** 2))
    for start in ik._cold_grid[::7]:
        sol = ik.solve(far, m, x_idx, start, smooth=False)
        cost = (sol.err_m / c.length_unit_m) ** 2 + c.lambda_o * sol.opposition**2
        assert cost + c.cold_rest_weight * float(np.sum((sol.q - ik.cold_start) ** 2)) >= best - 1e-12
    for bad in ({"cold_grid": 0}, {"cold_reach_m": -1.0}, {"cold_start": (0.0, 0.0, np.nan, 0.0)}):
        with pytest.raises(ConfigError):
            ThumbIKConfig(**bad)  # type: ignore[arg-type]


def test_arrays_of_other_shapes_are_refused_before_the_kernel(hand) -> None:  # type: ignore[no-untyped-def]
    """The compiled kernel reads its arrays without bounds checks: a (2,) target gave another answer, silently."""
    from retarget.errors import InvalidInputError
    from retarget.thumb_ik import ThumbIK

    ik = ThumbIK(hand.finger_chain("thumb"))
    with pytest.raises(InvalidInputError, match=r"\(3,\) target, .* got \(2,\), \(3,\)"):
        ik.solve(np.array([0.05, 0.05]), np.array([1.0, 0.0, 0.0]), np.zeros(3), ik.cold_start)
    with pytest.raises(InvalidInputError, match=r"\(4,\) start"):
        ik.solve(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.zeros(3), np.zeros(1))
