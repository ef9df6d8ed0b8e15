"""The wire contract: versioned messages, encoded with `protocol.codec`.

Every message is a MessagePack map with `v` (protocol version) and `kind`; observations and
everything the coordinator publishes may be JSON too (`codec.ENCODINGS`). New fields get
defaults so that older peers' messages still decode; a different major version is refused.
Decoding validates types, shapes and finiteness and raises `DecodeError` naming the field.

By group: `wire` (the version, request limits, checked fields), `spec` (the game as a map),
`pool` (solve request and reply), `robot` (observation and control), `outputs` (prediction,
belief, step status, error).
"""

from ..codec import DecodeError
from .wire import (
    PROTOCOL_VERSION, BELIEF_SCHEMA, STATUS_SCHEMA, MAX_ID_CHARS, MAX_OBSERVATION_BYTES, RequestLimits, LIMITS,
    REFUSAL_PREFIX, BUSY_PREFIX)
from .spec import spec_to_wire, spec_from_wire
from .pool import (
    GameJob, SolveRequest, job_to_wire, encode_solve_request, oversized_request,
    decode_solve_request, GameResult, SolveReply, encode_solve_reply, decode_solve_reply)
from .robot import (
    Observation, encode_observation, decode_observation, oversized_observation, Control, control_map, encode_control, decode_control)
from .outputs import (
    Prediction, prediction_map, encode_prediction, decode_prediction, BeliefReport, belief_map, decode_belief,
    StepStatus, status_map, decode_status, ErrorReport, error_map, encode_error, decode_error, error_step)

__all__ = [
    "DecodeError", "PROTOCOL_VERSION", "BELIEF_SCHEMA", "STATUS_SCHEMA", "MAX_ID_CHARS", "MAX_OBSERVATION_BYTES",
    "RequestLimits", "LIMITS", "REFUSAL_PREFIX", "BUSY_PREFIX", "spec_to_wire",
    "spec_from_wire", "GameJob", "SolveRequest", "job_to_wire", "encode_solve_request",
    "oversized_request", "decode_solve_request", "GameResult", "SolveReply",
    "encode_solve_reply", "decode_solve_reply", "Observation", "encode_observation",
    "decode_observation", "oversized_observation", "Control", "control_map", "encode_control", "decode_control", "Prediction",
    "prediction_map", "encode_prediction", "decode_prediction", "BeliefReport", "belief_map", "decode_belief",
    "StepStatus", "status_map", "decode_status", "ErrorReport", "error_map", "encode_error", "decode_error",
    "error_step",
]
