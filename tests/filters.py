"""Estimator settings the tests pin where they follow an episode built on them."""

from lucidgames.services.estimation.estimator import EstimatorOptions
from lucidgames.services.estimation.ukf import UKFOptions

# the paper's filter (alpha 1, points projected, no relinearisation): for the tests of the
# batches' mechanics, whose games they count, and of episodes chosen under it
PAPER_FILTER = EstimatorOptions(ukf=UKFOptions(alpha=1.0), sigma_box=False, relinearizations=0)
