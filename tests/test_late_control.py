"""The simulated robot's answer to a control that does not come: the newest plan read at the
time now while it is fresh, then braking in the lane; never an old control held."""

import numpy as np

from lucidgames.protocol.messages import Control
from lucidgames.services.planning.safety import PLAN_FRESH_S
from lucidgames.services.planning.safety import minimal_risk
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.services.sim.late_control import late_control
from lucidgames.workers import dynamics


def test_a_late_control_reads_on_the_newest_plan_then_brakes():
    spec = make_scenario("overtaking", 2, 0).spec
    N = spec.n_knots
    U = np.zeros((N - 1, 2))
    U[:, 0] = np.linspace(-0.3, 0.3, N - 1)  # a control that changes every knot
    U[:, 1] = np.linspace(1.0, -2.0, N - 1)
    X = dynamics.rollout(np.array([[0.0, 5.4, 0.0, 25.0]]), U[None], spec.dt)[0]
    c = Control("demo", 7, U[0], X)
    x = np.array([X[0], [300.0, 9.0, 0.0, 25.0]])
    for k in (1, 2, 3):  # on the plan: its own control of each knot, recovered from its states
        u, braking = late_control(spec, c, 1.0, 1.0 + k * spec.dt, np.array([X[k], x[1]]))
        np.testing.assert_allclose(u, U[k], atol=1e-9)
        assert not braking
    # drifted 0.5 m to the right of it: turned back toward it
    off = X[2] - [0.0, 0.5, 0.0, 0.0]
    u, _ = late_control(spec, c, 1.0, 1.0 + 2 * spec.dt, np.array([off, x[1]]))
    assert u[0] > U[2, 0] and abs(u[1] - U[2, 1]) < 1e-9
    u, braking = late_control(spec, c, 1.0, 1.0 + PLAN_FRESH_S + 0.01, x)  # stale
    assert braking and np.array_equal(u, minimal_risk(spec, x)[0]) and u[1] < 0
    u, braking = late_control(spec, None, None, 1.0, x)  # none ever came
    assert braking and u[1] < 0
