"""Withdrawal with seed release (embedded needle) against independent facts."""

import numpy as np
import pytest

from conftest import FAST_EMBEDDED as FAST
from needleplan.insertion import InsertionSettings
from needleplan.needle import StickSlipLaw
from needleplan.scenario import load_scenario
from needleplan.withdrawal import simulate_withdrawal


@pytest.fixture(scope="module")
def problem():
    return load_scenario(None, FAST).build()


def settings():
    return InsertionSettings(step_mm=2.0, interaction="embedded")


def test_without_friction_or_tip_forces_seeds_land_where_released(problem):
    law = StickSlipLaw(0.0, 0.0, 0.0, 0.0)
    depths = [35.0, 20.0, 28.0]
    res = simulate_withdrawal(problem.tissue, problem.pose, law, depths, settings=settings())
    expected = problem.pose.insertion_point + np.outer(depths, problem.pose.direction)
    np.testing.assert_allclose(res.seeds_released_mm, expected, atol=1e-9)
    np.testing.assert_allclose(res.seeds_landed_mm, expected, atol=1e-6)


def test_friction_reverses_on_withdrawal_and_seeds_land_deeper_than_dropped(problem):
    res = simulate_withdrawal(
        problem.tissue, problem.pose, problem.law, [35.0, 25.0], settings=settings()
    )
    assert res.insertion.steps[-1].axial_force_N > 1.0  # pushing in
    assert min(s.axial_force_N for s in res.withdrawal_steps) < -0.5  # pulling out
    v = problem.pose.direction
    along = (res.seeds_landed_mm - res.seeds_released_mm) @ v
    # the deep seed drops right after the turn, while the tissue is still pushed in: it rests
    # shallower; the shallow one drops after 15 mm of outward drag: it rests deeper
    assert along[0] < 0.0 < along[1]
    for s in res.withdrawal_steps:
        scale = max(1.0, np.abs(s.needle_force_N).max())
        np.testing.assert_allclose(s.needle_force_N + s.support_force_N, 0.0, atol=1e-5 * scale)


def test_after_withdrawal_the_tissue_returns_to_rest(problem):
    """No needle and no load: the hyperelastic tissue has no history, so needles are independent."""
    from needleplan.embedded import EmbeddedInsertion
    from needleplan.fem.newton import solve_equilibrium
    from needleplan.insertion import depth_schedule

    run = EmbeddedInsertion(problem.tissue, problem.pose, problem.law, np.zeros((0, 3)), settings())
    run.enter()
    prev = 0.0
    for d in depth_schedule(40.0, 2.0):
        run.step(float(d), float(d - prev))
        prev = float(d)
    assert np.abs(run.u).max() > 1.0
    eq = solve_equilibrium(run.asm, run.supports, None, u_start=run.u)
    assert np.abs(eq.displacement).max() < 1e-6


def test_release_depth_outside_the_needle_is_refused(problem):
    from needleplan.errors import InsertionError

    with pytest.raises(InsertionError, match="release depths"):
        simulate_withdrawal(problem.tissue, problem.pose, problem.law, [45.0], settings=settings())


def test_release_optimizer_reaches_the_fixed_point_of_an_affine_landing_map():
    """Seeds land shifted by a depth-dependent offset: the iteration finds the exact aims."""
    from needleplan.planning.linefit import FrontPlane
    from needleplan.planning.release import optimize_release

    plane = FrontPlane.y_plane(70.0)
    planned = np.array([[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]])

    def land(pose, depths):
        released = pose.insertion_point + np.outer(depths, pose.direction)
        # the tissue carries each seed 10 % of its depth deeper and 1 mm up
        return released + 0.1 * np.outer(depths, pose.direction) + np.array([0.0, 0.0, 1.0])

    plan = optimize_release(land, planned, plane, tolerance_mm=1e-6, max_iterations=30)
    assert plan.converged
    np.testing.assert_allclose(plan.best.landed, planned, atol=1e-6)
    assert plan.iterations[0].errors_mm.max() > 1.0
