"""Every numerical tolerance of the tests, in one place, with why."""

FD_JACOBIAN = 1e-7  # central differences with step 1e-6 on O(1..100) quantities
# Hessian-vector products against central differences of gradients (step 1e-6): the
# gradients are O(1..100), so round-off leaves about 1e-8 / 1e-6 = 1e-5 relative
FD_HESSIAN = 1e-5
KKT = 1e-4  # per-player KKT residual (relative), the solver issue's bound
BEST_RESPONSE = 1e-3  # relative best-response gap, the solver issue's bound
CLEARANCE = -1e-4  # [m] minimum clearance allowed
VIOLATION = 1e-4  # largest constraint violation allowed
# Stacked-stationarity root found with finite-difference Jacobians of finite-difference
# gradients: its own accuracy is about 1e-6 in the controls, hence this comparison bound.
STACKED_ROOT = 1e-4
SAME_EQUILIBRIUM = 1e-4  # [m], [rad], [m/s]: two solves of one game agree to this
KF_MATCH = 1e-9  # UKF vs KF on a linear-Gaussian model: equal up to round-off
