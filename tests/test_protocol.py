import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lucidgames.protocol import codec, keys
from lucidgames.protocol.codec import DecodeError
from lucidgames.protocol.messages import (
    PROTOCOL_VERSION, GameJob, Observation, SolveRequest, decode_observation, decode_solve_request,
    encode_observation, encode_solve_request, job_to_wire, spec_from_wire, spec_to_wire,
)
from lucidgames.services.scene.scenarios import make_scenario
from lucidgames.protocol.game import GameProblem
from lucidgames.protocol.solution import SolverOptions


def _request(seed=0, players=3, warm=False):
    sc = make_scenario("obstacle", players, seed)
    pb = GameProblem(sc.spec, sc.x0, sc.theta)
    ws = None
    if warm:
        N = sc.spec.n_knots
        ws = (np.ones((players, N, 4)), np.zeros((players, N - 1, 2)))
    return SolveRequest("b1", (GameJob("g0", pb, ws, SolverOptions(max_iterations=7)),))


@settings(max_examples=50, deadline=None)
@given(hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64]), hnp.array_shapes(min_dims=0, max_dims=4, max_side=5)))
def test_arrays_round_trip(arr):
    out = codec.unpack(codec.pack({"a": arr}))["a"]
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


def test_solve_request_round_trip():
    req = _request(warm=True)
    back = decode_solve_request(encode_solve_request(req))
    g, h = req.games[0], back.games[0]
    assert back.batch == "b1" and h.id == "g0"
    assert h.problem.spec == g.problem.spec
    np.testing.assert_array_equal(h.problem.x0, g.problem.x0)
    np.testing.assert_array_equal(h.warm_start[0], g.warm_start[0])
    assert h.options == g.options


def test_urgency_travels_and_is_absent_when_not_asked():
    req = _request()
    assert "urgent" not in codec.unpack(encode_solve_request(req))  # an older worker never sees it
    assert decode_solve_request(encode_solve_request(req)).urgent is False
    urgent = SolveRequest(req.batch, req.games, urgent=True)
    assert decode_solve_request(encode_solve_request(urgent)).urgent is True
    for bad in (1, "yes", None):
        with pytest.raises(DecodeError, match="urgent: expected true or false"):
            decode_solve_request(_mutated(lambda m, bad=bad: m.update(urgent=bad)))


def test_options_on_the_wire_are_the_changed_ones_only(monkeypatch):
    """An older worker refuses option names it does not know; a request leaves out every
    option at its default, so that such a worker still takes it (simulated here by a decoder
    whose options lack the newest field), and the decoded options are the same."""
    req = _request()
    sent = job_to_wire(req.games[0])["options"]
    assert sent == {"max_iterations": 7}
    back = decode_solve_request(encode_solve_request(req))
    assert back.games[0].options == req.games[0].options
    from lucidgames.protocol import solution

    known = {f.name for f in dataclasses.fields(SolverOptions)} - {"qp_active_set_tries"}
    real = solution.SolverOptions.from_mapping.__func__

    def older(cls, values):
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown solver option(s) {unknown}")
        return real(cls, values)

    monkeypatch.setattr(solution.SolverOptions, "from_mapping", classmethod(older))
    from lucidgames.protocol.messages import spec as messages

    messages._options_cached.cache_clear()
    assert decode_solve_request(encode_solve_request(req)).games[0].options.max_iterations == 7
    changed = SolveRequest("b2", (dataclasses.replace(req.games[0], options=SolverOptions(qp_active_set_tries=0)),))
    with pytest.raises(DecodeError, match="qp_active_set_tries"):
        decode_solve_request(encode_solve_request(changed))
    messages._options_cached.cache_clear()


def test_spec_round_trip_for_every_scenario():
    for name in ("overtaking", "merging", "obstacle"):
        spec = make_scenario(name, 4, 1).spec
        assert spec_from_wire(spec_to_wire(spec)) == spec
    spec = dataclasses.replace(spec, recovery_knots=4, lane_weights=(10.0, 1.0, 1.0, 1.0),
                               road_margins=(0.2, 0.0, 0.0, 0.0))
    back = spec_from_wire(spec_to_wire(spec))
    assert back.recovery_knots == 4 and back.lane_weights == (10.0, 1.0, 1.0, 1.0)
    assert back.road_margins == (0.2, 0.0, 0.0, 0.0) and back == spec


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_is_a_decode_error(data):
    with pytest.raises(DecodeError):
        decode_solve_request(data)


def _mutated(mutate):
    msg = codec.unpack(encode_solve_request(_request()))
    mutate(msg)
    return codec.pack(msg)


@pytest.mark.parametrize("mutate, match", [
    (lambda m: m.update(v=PROTOCOL_VERSION + 1), "protocol version"),
    (lambda m: m.update(kind="observation"), "expected a 'solve_request'"),
    (lambda m: m["games"][0].update(x0=np.full((3, 4), np.nan)), r"x0: contains NaN"),
    (lambda m: m["games"][0].update(x0=np.zeros((2, 4))), r"x0: shape \(2, 4\), expected \(3, 4\)"),
    (lambda m: m["games"][0].update(theta=np.array([[25.0, 1.8, -1.0]] * 3)), "aggressiveness"),
    (lambda m: m["games"][0].update(bogus=1), "unknown field"),
    (lambda m: m["games"][0]["options"].update(max_iteratons=3), "max_iteratons"),
    (lambda m: m["games"][0]["spec"]["road"].update(y_max="high"), "y_max"),
    (lambda m: m["games"][0]["spec"].update(recovery_knots="ten"), "recovery_knots: expected an integer"),
    (lambda m: m["games"][0]["spec"].update(recovery_knots=-1), "recovery_knots: need an integer >= 0"),
    (lambda m: m["games"][0]["spec"].update(lane_weights=[1.0]), "lane_weights: need one positive"),
    (lambda m: m["games"][0]["spec"].update(road_margins=[-1.0, 0.0]), "road_margins: need one margin"),
    (lambda m: m["games"][0]["spec"].update(road_margins="wide"), "road_margins: expected a list"),
    (lambda m: m["games"][0].pop("theta"), "missing field 'theta'"),
    (lambda m: m.update(games=[]), "empty"),
])
def test_invalid_requests_name_the_problem(mutate, match):
    with pytest.raises(DecodeError, match=match):
        decode_solve_request(_mutated(mutate))


def test_decoded_specs_and_options_are_not_confused_by_equal_values():
    # the decoders cache by map; a boolean option given as 1 must still be refused after the
    # same map with True was accepted (1 == True in Python)
    good = _mutated(lambda m: m["games"][0]["options"].update(certify=True))
    assert decode_solve_request(good).games[0].options.certify is True
    with pytest.raises(DecodeError, match="certify: expected a boolean"):
        decode_solve_request(_mutated(lambda m: m["games"][0]["options"].update(certify=1)))
    # an integer where the spec has a float is the same game
    back = decode_solve_request(_mutated(lambda m: m["games"][0]["spec"].update(dt=1)))
    assert back.games[0].problem.spec.dt == 1.0


def test_truncated_array_bytes_are_refused():
    msg = codec.unpack(encode_solve_request(_request()))
    wire = job_to_wire(_request().games[0])
    wire["x0"] = {"__nd__": 1, "dtype": "<f8", "shape": [3, 4], "data": b"\x00" * 8}
    msg["games"] = [wire]
    with pytest.raises(DecodeError, match="bytes for shape"):
        decode_solve_request(codec.pack(msg))


def test_observation_round_trip_and_validation():
    o = Observation("demo", 3, 0.45, np.arange(12.0).reshape(3, 4))
    back = decode_observation(encode_observation(o), players=3)
    assert back.step == 3 and back.t == 0.45
    np.testing.assert_array_equal(back.x, o.x)
    with pytest.raises(DecodeError, match=r"shape \(3, 4\), expected \(4, 4\)"):
        decode_observation(encode_observation(o), players=4)


def test_keys_are_namespaced_and_refuse_wildcards():
    assert keys.worker_solve("lucid", "w1") == "lucid/workers/w1/solve/demo"
    assert keys.worker_solve("lucid", "w1", "ramp/2") == "lucid/workers/w1/solve/ramp/2"
    assert keys.solve_requester("lucid", "w1", "lucid/workers/w1/solve/ramp/2") == "ramp/2"
    for other in ("lucid/workers/w1/solve", "lucid/workers/w1/solve/", "lucid/workers/w2/solve/demo",
                  "lucid/workers/w1/solve/*"):
        assert keys.solve_requester("lucid", "w1", other) is None
    with pytest.raises(ValueError, match="requester"):
        keys.worker_solve("lucid", "w1", "**")
    assert keys.belief("lucid", "demo") == "lucid/demo/belief"
    zid = "9e1f11f5ec6bf2cfe119b0becb768e74"
    assert keys.worker_token("lucid", "w1", zid) == f"lucid/workers/w1/{zid}"
    assert keys.worker_of_token("lucid", f"lucid/workers/w1/{zid}") == ("w1", zid)
    # a token without a session id, or with something else in its place, is no worker's
    for other in ("lucid/workers/w1", "lucid/workers/w1/solve", f"lucid/workers/w1/{zid}/x", f"other/workers/w1/{zid}"):
        assert keys.worker_of_token("lucid", other) is None
    with pytest.raises(ValueError):
        keys.worker_token("lucid", "w1", "not-a-zid")
    for bad in ("", "a/*", "a/**", "a b", "a$b"):
        with pytest.raises(ValueError):
            keys.namespace(bad)


def test_a_result_carries_its_potential_and_a_peer_without_it_reads_as_nan():
    from lucidgames.protocol.messages import GameResult, SolveReply, decode_solve_reply, encode_solve_reply
    from lucidgames.workers.solver import solve_game

    pb = _request(players=2).games[0].problem
    sol = solve_game(pb)
    back = decode_solve_reply(encode_solve_reply(SolveReply("b", "w", (GameResult.from_solution("g", sol),))))
    assert back.results[0].potential == sol.potential and np.isfinite(sol.potential)
    msg = codec.unpack(encode_solve_reply(SolveReply("b", "w", (GameResult("g", "solved"),))))
    del msg["results"][0]["potential"]  # an older peer's reply
    assert np.isnan(decode_solve_reply(codec.pack(msg)).results[0].potential)
    msg["results"][0]["potential"] = "low"
    with pytest.raises(DecodeError, match="potential: expected a number"):
        decode_solve_reply(codec.pack(msg))


@pytest.mark.parametrize("ids, message", [
    (["a"], "one id"), (["a", 3], "one id"), (["a", "a"], "appears twice"), (["a", "x" * 65], "one id"),
])
def test_observation_ids_are_one_distinct_string_per_row(ids, message):
    msg = {"v": 1, "kind": "observation", "scene": "s", "step": 0, "t": 0.0, "x": [[0, 0, 0, 1], [5, 0, 0, 1]], "ids": ids}
    with pytest.raises(DecodeError, match=message):
        decode_observation(msgpack.packb(msg))
    msg["ids"] = ["ego", "car 7"]
    assert decode_observation(msgpack.packb(msg)).ids == ("ego", "car 7")


def test_every_output_message_decodes_to_what_was_encoded_and_refuses_a_malformed_one():
    """Prediction, belief, step status and error: each has a dataclass, an encoder and a
    decoder; a round trip gives the values back, and a field of the wrong type is refused."""
    from lucidgames.protocol.messages import (BeliefReport, ErrorReport, Prediction, StepStatus, belief_map,
                                              decode_belief, decode_error, decode_prediction, decode_status,
                                              encode_error, encode_prediction, status_map)

    rng = np.random.default_rng(3)
    w = np.array([[np.nan] * 3, [0.2, 0.5, 0.3]])
    p = Prediction(scene="demo", step=4, t=0.6, X_mean=rng.normal(size=(2, 5, 4)), X_sigma=rng.normal(size=(7, 2, 5, 4)),
                   ellipse_centers=rng.normal(size=(1, 4, 2)), ellipse_shapes=rng.normal(size=(1, 4, 2, 2)),
                   ids=("ego", "car7"), other_ids=("far",), X_others=rng.normal(size=(1, 5, 4)),
                   hypotheses=("game", "constant-velocity", "fading-acceleration"), weights=w)
    q = decode_prediction(encode_prediction(p))
    for f in ("X_mean", "X_sigma", "ellipse_centers", "ellipse_shapes", "X_others"):
        np.testing.assert_array_equal(getattr(q, f), getattr(p, f))
    np.testing.assert_array_equal(q.weights, w)  # the robot's NaN row stands
    assert (q.scene, q.step, q.t, q.ids, q.other_ids, q.hypotheses) == (p.scene, p.step, p.t, p.ids, p.other_ids,
                                                                        p.hypotheses)
    bare = decode_prediction(encode_prediction(Prediction(scene="d", step=0, t=0.0, X_mean=p.X_mean,
                                                          X_sigma=np.zeros((0, 2, 5, 4)))))
    assert bare.ellipse_centers is None and bare.ids == () and bare.weights is None
    bad = codec.unpack(encode_prediction(p))
    bad["X_sigma"] = rng.normal(size=(7, 3, 5, 4))  # rows that are not X_mean's
    with pytest.raises(DecodeError, match="X_sigma"):
        decode_prediction(codec.pack(bad))

    b = BeliefReport(scene="demo", step=3, t=0.45, agents=(1, 2), param_names=("agent1.speed", "agent2.speed"),
                     mean=np.array([20.0, 22.0]), cov=np.eye(2))
    c = decode_belief(codec.pack(belief_map(b)))
    assert (c.scene, c.step, c.t, c.agents, c.param_names) == (b.scene, b.step, b.t, b.agents, b.param_names)
    np.testing.assert_array_equal(c.mean, b.mean)
    np.testing.assert_array_equal(c.cov, b.cov)
    with pytest.raises(DecodeError, match="schema"):
        decode_belief(codec.pack({**belief_map(b), "schema": "other/1"}))

    s = StepStatus(scene="demo", step=3, t=0.45, players=3, games=14, failed=1, redispatched=0, update="done",
                   inflated=(2,), plan_status="solved", fallback="", reselected=False, skipped_observations=0,
                   refused_observations=1, step_time_s=0.02, late=1, in_game=("ego", "a"),
                   out_of_game=(("b", "off the road"),), control_latency_s=0.01, nis=(3.5, 40.0),
                   information=((0.2, 0.01, 0.0), (0.0, 0.3, 0.05)))
    assert decode_status(codec.pack(status_map(s))) == s
    with pytest.raises(DecodeError, match="games"):
        decode_status(codec.pack({**status_map(s), "games": "many"}))
    with pytest.raises(DecodeError, match="information"):
        decode_status(codec.pack({**status_map(s), "information": [[0.1, 0.2]]}))
    with pytest.raises(DecodeError, match="nis"):
        decode_status(codec.pack({**status_map(s), "nis": ["high"]}))
    # a peer of an earlier release sends neither: no update's signals
    old = {k: v for k, v in status_map(s).items() if k not in ("nis", "information")}
    assert decode_status(codec.pack(old)).nis == () and decode_status(codec.pack(old)).information == ()

    e = ErrorReport("observation", "step 3 is not after 4", 3)
    assert decode_error(encode_error(e)) == e
    with pytest.raises(DecodeError, match="error"):
        decode_error(codec.pack({"v": PROTOCOL_VERSION, "kind": "error", "where": "x", "error": 5}))


def test_every_output_in_json_reads_back_as_its_messagepack_form_does():
    """The JSON form (arrays as nested lists, NaN as null) decodes to the same values, an
    empty stack of sigma-point trajectories keeps its shape, and the text is plain JSON."""
    import json

    from lucidgames.protocol.messages import (Control, ErrorReport, Prediction, StepStatus, decode_control,
                                              decode_error, decode_prediction, decode_status, encode_control,
                                              encode_error, encode_prediction, status_map)

    rng = np.random.default_rng(5)
    c = Control("demo", 7, rng.normal(size=2), rng.normal(size=(6, 4)))
    text = encode_control(c, "json")
    assert json.loads(text)["u"] == c.u.tolist()
    d = decode_control(text)
    np.testing.assert_array_equal(d.plan, c.plan)
    assert (d.scene, d.step) == ("demo", 7)
    w = np.array([[np.nan] * 2, [0.25, 0.75]])
    p = Prediction(scene="demo", step=1, t=0.15, X_mean=rng.normal(size=(2, 6, 4)), X_sigma=np.zeros((0, 2, 6, 4)),
                   hypotheses=("game", "constant-velocity"), weights=w)
    text = encode_prediction(p, "json")
    assert json.loads(text)["weights"][0] == [None, None]
    q = decode_prediction(text)
    assert q.X_sigma.shape == (0, 2, 6, 4) and q.ellipse_centers is None
    np.testing.assert_array_equal(q.weights, w)
    np.testing.assert_array_equal(q.X_mean, p.X_mean)
    s = StepStatus(scene="demo", step=3, t=0.45, players=3, games=14, failed=1, redispatched=0, update="done",
                   inflated=(2,), plan_status="solved", fallback="", reselected=False, skipped_observations=0,
                   refused_observations=1, step_time_s=0.02, in_game=("ego", "a"), out_of_game=(("b", "far"),))
    assert decode_status(codec.encode_as(status_map(s), "json")) == s
    e = ErrorReport("observation", "bad", None)
    assert decode_error(encode_error(e, "json")) == e
    with pytest.raises(ValueError, match="format 'xml'"):
        codec.encode_as({}, "xml")


def test_a_session_listening_beyond_loopback_without_tls_is_named_for_its_warning(capsys):
    from lucidgames.protocol.session import exposed_endpoints, make_config, open_session
    from tests.zenoh_helpers import free_endpoint

    cfg = make_config(listen=["tcp/0.0.0.0:7447", "tcp/127.0.0.1:7448", "tcp/[::1]:7449", "tcp/192.168.1.5:7447",
                              "tls/0.0.0.0:7450", "tcp/localhost:7451"])
    assert exposed_endpoints(cfg) == ["tcp/0.0.0.0:7447", "tcp/192.168.1.5:7447"]
    with open_session(make_config(listen=[free_endpoint()])):
        pass
    assert "without --secure" not in capsys.readouterr().err
