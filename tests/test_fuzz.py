"""A short run of `lucidgames fuzz` on every endpoint (the long run is the command's)."""

from lucidgames.services.tools.fuzz import ENDPOINTS, fuzz
import pytest

pytestmark = pytest.mark.slow  # starts Zenoh sessions and worker or service processes


def test_every_fuzzed_input_is_answered_or_refused_and_the_services_still_answer_right():
    results = fuzz(list(ENDPOINTS), 40, seed=3)
    by = {r.endpoint: r for r in results}
    assert set(by) == set(ENDPOINTS)
    for r in results:
        assert r.cases == 40 and r.silent == 0 and r.crashes == 0, r
        assert r.answered + r.unsendable == r.cases, r
        assert r.after_ok, r  # a valid input afterwards gets the answer a fresh service gives
    # the junk was seen as junk: refusals from the worker's decoder and the coordinator's checks
    assert by["worker"].refused >= 1 and by["observation"].refused >= 1
