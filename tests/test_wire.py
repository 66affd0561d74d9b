"""The wire codec: round trips of every message, and malformed input rejected without a crash."""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import re
import subprocess
import sys
import time
import typing

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dcuav.common.domain import messages

# ---------------------------------------------------------------------------------------------
from dcuav.common.net import wire

# Sample messages: one instance of every registered type, built from its type hints.


def _sample_value(hint, name: str, rng: np.random.Generator, meta: dict):
    origin = typing.get_origin(hint)
    if origin in (typing.Union, __import__("types").UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _sample_value(args[0], name, rng, meta)
    if origin is typing.Literal:
        return typing.get_args(hint)[-1]
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_sample_value(args[0], name, rng, meta) for _ in range(2))
        return tuple(_sample_value(a, name, rng, {}) for a in args)
    if origin is list:
        return [_sample_value(typing.get_args(hint)[0], name, rng, meta) for _ in range(2)]
    if origin is dict:
        return {"a": _sample_value(typing.get_args(hint)[1], name, rng, meta)}
    if dataclasses.is_dataclass(hint):
        return sample_message(hint, rng)
    if hint is np.ndarray:
        shape = tuple(3 if s is None else s for s in meta.get("shape", (3, 12)))
        return rng.normal(size=shape)
    if hint is bool:
        return True
    if hint is int:
        return int(max(meta.get("ge", 0), 3))
    if hint is float:
        return float(max(meta.get("ge", 0.0), 1.5))
    if hint is str:
        return "uav1"
    raise AssertionError(f"no sample for {hint}")


def sample_message(cls, rng=None):
    rng = rng or np.random.default_rng(0)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata.get("wire", {}))
        meta.setdefault("shape", (3, 12))
        kwargs[f.name] = _sample_value(hints[f.name], f.name, rng, meta)
    return cls(**kwargs)


def _rigid_state(rng, rows: int = 9, **changes):
    """A rigid-body UAV's report at t = 4 s: its 10 Hz track since t = 3 s and the wind at each
    sample of it."""
    track = np.column_stack([3 + np.arange(1, rows + 1) / 10, rng.normal(size=(rows, 12))])
    wind = [1.0, -0.5, 0.0] + 0.6 * rng.normal(size=(rows, 3))
    fields = dict(uav_id="uav1", sim_time_s=4.0, state=rng.normal(size=12), plan_id=2)
    return messages.UavState(**{**fields, "track": track, "wind_mps": wind, **changes})


def examples():
    """Hand-written messages (realistic values); every other type gets a generated instance."""
    rng = np.random.default_rng(7)
    conflict = messages.Conflict(
        sim_time_s=4.5, step=4, obstacle_id="ball1", clearance_m=-0.25,
        uav_position_m=np.array([7.0, 15.0, 18.0]), uav_velocity_mps=np.array([0.5, 2.6, 4.3]),
        obstacle_position_m=np.array([7.2, 15.1, 18.3]),
        obstacle_velocity_mps=np.array([0.0, 0.5, 0.0]),
    )  # fmt: skip
    states = rng.normal(size=(21, 12))
    return [
        conflict,
        messages.UavState(uav_id="uav1", sim_time_s=3.0, state=rng.normal(size=12), plan_id=2),
        messages.UavState(uav_id="uav2", sim_time_s=0.0, state=np.zeros(12), reached=True),
        _rigid_state(rng),
        messages.PlanProposal(
            uav_id="uav1",
            plan_id=3,
            sim_time_s=2.0,
            dt_s=1.0,
            purpose="goal",
            target_m=np.array([10.0, 33.0, 45.0]),
            intermediate_goals_m=np.array([[6.0, 13, 20]]),
            leg_ends=(10, 20),
            states=states,
            controls=rng.normal(size=(20, 4)),
            converged=False,
            feasible=True,
            max_residual=math.inf,
            solve_time_s=0.12,
        ),  # fmt: skip
        messages.PlanProposal(
            uav_id="uav1",
            plan_id=0,
            sim_time_s=0.0,
            dt_s=0.5,
            purpose="hold",
            target_m=np.array([5.0, 7.0, 2.0]),
            intermediate_goals_m=np.zeros((0, 3)),
            leg_ends=(10,),
            states=states[:11],
            controls=np.zeros((10, 4)),
        ),  # fmt: skip
        messages.Verdict(
            uav_id="uav1",
            plan_id=3,
            sim_time_s=2.0,
            decision="intermediate_goals",
            intermediate_goals_m=np.array([[6.0, 13.0, 20.0], [9.0, 20.0, 25.0]]),
            safe=False,
            min_clearance_m=-0.25,
            conflict=conflict,
            attempt=1,
            reason="ball1 at t=4.5 s",
        ),  # fmt: skip
        messages.Verdict(
            uav_id="uav1",
            plan_id=3,
            sim_time_s=2.0,
            decision="hold",
            hold_target_m=np.array([5.0, 7.0, 2.0]),
            safe=False,
        ),  # fmt: skip
        messages.Verdict(uav_id="uav1", plan_id=4, sim_time_s=2.0, decision="approved"),
        messages.Observations(
            sim_time_s=1.0,
            times_s=np.array([0.8, 0.9]),
            ids=("ball1", "wall"),
            shapes=("sphere", "box"),
            half_sizes_m=np.array([[1.5] * 3, [15.0, 0.5, 30.0]]),
            yaw_rad=np.array([0.0, 0.3]),
            positions_m=np.array([[7.0, 15.4, 18.0]] * 2),
        ),
        messages.Envelopes(
            sim_time_s=1.0,
            ids=("ball1",),
            shapes=("sphere",),
            positions_m=np.array([[7.0, 15.5, 18.0]]),
            velocities_mps=np.array([[0.0, 0.5, 0.0]]),
            half_sizes_m=np.array([[1.5] * 3]),
            yaw_rad=np.zeros(1),
            inflation_m=np.array([0.4]),
            observed_s=np.array([0.9]),
        ),
        messages.ObstacleStates(
            sim_time_s=1.0,
            ids=("ball1", "wall"),
            shapes=("sphere", "box"),
            positions_m=np.array([[7.0, 15.5, 18.0], [15.0, 25.0, 30.0]]),
            velocities_mps=np.array([[0.0, 0.5, 0.0], [0.0, 0.0, 0.0]]),
            half_sizes_m=np.array([[1.5, 1.5, 1.5], [15.0, 0.5, 30.0]]),
            yaw_rad=np.array([0, 0.3]),
        ),  # fmt: skip
        messages.ObstacleStates(
            sim_time_s=0.0,
            ids=(),
            shapes=(),
            positions_m=np.zeros((0, 3)),
            velocities_mps=np.zeros((0, 3)),
            half_sizes_m=np.zeros((0, 3)),
            yaw_rad=np.zeros(0),
        ),  # fmt: skip
        wire.Tick(step=3, sim_time_s=3.0),
        wire.Turn(uav_id="uav1", step=3, round=0, verdict=None),
        wire.Turn(
            uav_id="uav1",
            step=2,
            round=1,
            verdict=messages.Verdict(
                uav_id="uav1",
                plan_id=3,
                sim_time_s=2.0,
                decision="hold",
                hold_target_m=np.array([5.0, 7.0, 2.0]),
                conflict=conflict,
            ),
        ),  # fmt: skip
        wire.Answer(uav_id="uav1", step=3, round=2, proposal=None),
        wire.RunEvent(sim_time_s=2.0, source="gcu", kind="verdict", text="uav1 approved"),
        wire.RunDone(sim_time_s=31.0, reason="all goals reached", ok=True, summary_json="{}"),
    ]


def _instances():
    out = examples()
    covered = {type(m) for m in out}
    for cls in wire.message_types().values():
        if cls not in covered:
            out.append(sample_message(cls))
    return out


INSTANCES = _instances()
VALID = [wire.encode(m) for m in INSTANCES]


def test_every_registered_type_has_an_instance():
    assert {type(m) for m in INSTANCES} == set(wire.message_types().values())


@pytest.mark.parametrize("msg", INSTANCES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    back = wire.round_trip(msg)
    assert wire.fields_equal(msg, back), (msg, back)
    # And the same bytes again: encoding is a function of the message.
    assert wire.encode(back) == wire.encode(msg)


def test_messages_module_is_registered():
    names = set(wire.message_types())
    for cls in messages.MESSAGE_TYPES:
        assert cls.__name__ in names


def test_decoded_arrays_are_owned_float64():
    arr = np.arange(24, dtype=float).reshape(2, 12)
    back = PROBE.decode(PROBE.encode(_Probe(arr)), _Probe)
    assert back.states.flags.writeable and back.states.dtype == np.float64
    assert np.array_equal(back.states, arr)


def test_message_arrays_arrive_read_only():
    """The codec hands over owned copies; the message classes then make them read-only, as in
    the in-process loop (what the module docstring says)."""
    state = messages.UavState("uav1", 0.0, np.arange(12.0))
    back = wire.round_trip(state)
    assert not back.state.flags.writeable
    assert np.array_equal(back.state, state.state)


def test_the_runtime_codec_cannot_be_changed():
    assert not hasattr(wire.CODEC, "register")
    with pytest.raises(TypeError):
        wire.CODEC._types["Extra"] = _Probe  # type: ignore[index]
    assert "_Probe" not in wire.message_types() and "_Probe" in PROBE.types


def test_non_native_byte_order_and_float32_arrive_as_float64():
    arr = np.arange(24, dtype=">f4").reshape(2, 12)
    back = wire.round_trip(codec=PROBE, msg=_Probe(arr))
    assert back.states.dtype == np.float64
    assert np.array_equal(back.states, arr.astype(float))


def test_nan_inside_arrays_survives():
    arr = np.full((2, 12), np.nan)
    assert np.isnan(wire.round_trip(codec=PROBE, msg=_Probe(arr)).states).all()


# ---------------------------------------------------------------------------------------------
# A probe type with constraints, registered for these tests only.
@dataclasses.dataclass(frozen=True)
class _Probe:
    states: np.ndarray = dataclasses.field(metadata=wire.spec(shape=(None, 12)))
    count: int = dataclasses.field(default=1, metadata=wire.spec(ge=0))
    speed_mps: float = 0.0
    label: str = "x"
    mode: typing.Literal["a", "b"] = "a"
    maybe: float | None = None

    def __post_init__(self):
        if self.label == "forbidden":
            raise ValueError("label: forbidden is not allowed")


PROBE = wire.Codec(_Probe)  # a codec of its own: the runtime's codec is not touched


def _body(**overrides):
    good = PROBE.encode(_Probe(np.zeros((2, 12))))
    obj = msgpack.unpackb(good, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    obj["body"].update(overrides)
    return msgpack.packb(obj, use_bin_type=True)


def _array_ext(dtype: str, shape, raw: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb([dtype, list(shape)]) + raw)


@pytest.mark.parametrize(
    ("payload", "field", "words"),
    [
        (_body(count="3"), "_Probe.count", "must be an int"),
        (_body(count=True), "_Probe.count", "must be an int"),
        (_body(count=-1), "_Probe.count", ">= 0"),
        (_body(speed_mps="fast"), "_Probe.speed_mps", "must be a number"),
        (_body(speed_mps=float("nan")), "_Probe.speed_mps", "NaN"),
        (_body(label=7), "_Probe.label", "must be a string"),
        (_body(label="x" * 5000), "_Probe.label", "longer than"),
        (_body(label="forbidden"), "_Probe", "rejected by _Probe"),
        (_body(mode="c"), "_Probe.mode", "must be one of"),
        (_body(maybe="1"), "_Probe.maybe", "matches none"),
        (_body(states=[[0.0] * 12]), "_Probe.states", "must be an array"),
        (_body(states=_array_ext("<f8", (2, 11), bytes(8 * 22))), "_Probe.states", "shape"),
        (_body(states=_array_ext("<f8", (2, 12), bytes(8 * 23))), "array", "itemsize"),
        (_body(states=_array_ext("|O", (2, 12), bytes(8 * 24))), "array.dtype", "not one of"),
        (_body(states=_array_ext("<i8", (2, 12), bytes(8 * 24))), "_Probe.states", "float"),
        (_body(states=_array_ext("<f8", (1,) * 5, bytes(8))), "array.shape", "at most"),
        (_body(states=_array_ext("<f8", (-1, 12), b"")), "array.shape", "dimensions"),
        (_body(states=_array_ext("<f8", (2**40, 12), b"")), "array.shape", "dimensions"),
        (_body(states=_array_ext("<f8", (2**30, 2**30), b"")), "array", "itemsize"),
        (_body(states=msgpack.ExtType(9, b"")), "ext", "unknown msgpack ext"),
        (_body(states=msgpack.ExtType(wire.ARRAY_EXT, b"\xc1")), "array", "header"),
        (_body(extra=1), "_Probe", "unknown fields"),
    ],
)
def test_malformed_fields_are_rejected_by_name(payload, field, words):
    with pytest.raises(wire.WireError) as info:
        PROBE.decode(payload)
    assert info.value.field == field
    assert words in str(info.value)


def test_missing_field():
    obj = msgpack.unpackb(PROBE.encode(_Probe(np.zeros((1, 12)))), raw=False, ext_hook=_keep_ext)
    del obj["body"]["label"]
    with pytest.raises(wire.WireError, match="missing fields"):
        PROBE.decode(msgpack.packb(obj, use_bin_type=True))


def _keep_ext(code, data):
    return msgpack.ExtType(code, data)


@pytest.mark.parametrize(
    ("envelope", "words"),
    [
        ({"v": 2, "type": "Tick", "body": {}}, "unsupported schema version"),
        ({"v": "1", "type": "Tick", "body": {}}, "unsupported schema version"),
        ({"v": 1, "type": "Nope", "body": {}}, "unknown message type"),
        ({"v": 1, "type": "Tick"}, "keys must be exactly"),
        ({"v": 1, "type": "Tick", "body": [], "x": 1}, "keys must be exactly"),
        ({"v": 1, "type": "Tick", "body": []}, "must be a map"),
        ([1, 2, 3], "must be a map"),
        ("hello", "must be a map"),
    ],
)
def test_bad_envelopes(envelope, words):
    with pytest.raises(wire.WireError, match=words):
        wire.decode(msgpack.packb(envelope))


@pytest.mark.parametrize(
    ("msg", "words"),
    [
        (lambda: wire.Tick(step=-1, sim_time_s=0.0), "Tick.step"),
        (lambda: wire.Turn(uav_id="a/b", step=0, round=0, verdict=None), "Turn.uav_id"),
        (
            lambda: wire.Turn(
                uav_id="uav1", step=0, round=0,
                verdict=messages.Verdict(uav_id="uav2", plan_id=0, sim_time_s=0.0,
                                         decision="approved"),
            ),
            "Turn.verdict.uav_id",
        ),
        (lambda: wire.Answer(uav_id="uav1", step=0, round=2**31, proposal=None), "Answer.round"),
    ],
)  # fmt: skip
def test_protocol_messages_check_themselves(msg, words):
    with pytest.raises(ValueError, match=words):
        msg()


def test_a_turn_for_another_uav_is_rejected_at_the_edge():
    good = wire.encode(wire.Turn(uav_id="uav1", step=0, round=0, verdict=None))
    obj = msgpack.unpackb(good, raw=False, ext_hook=_keep_ext)
    verdict = wire.encode(
        messages.Verdict(uav_id="uav2", plan_id=0, sim_time_s=0.0, decision="approved")
    )
    vobj = msgpack.unpackb(verdict, raw=False, ext_hook=_keep_ext)
    obj["body"]["verdict"] = {"type": vobj["type"], "body": vobj["body"]}
    with pytest.raises(wire.WireError, match="rejected by Turn: Turn.verdict.uav_id"):
        wire.decode(msgpack.packb(obj, use_bin_type=True))


def test_wrong_type_on_a_key_is_rejected():
    payload = wire.encode(wire.Tick(step=1, sim_time_s=1.0))
    with pytest.raises(wire.WireError, match="expected RunDone"):
        wire.decode(payload, wire.RunDone)


def test_every_truncation_is_rejected():
    for payload in [PROBE.encode(_Probe(np.ones((4, 12)), label="truncate me")), *VALID]:
        for n in range(len(payload)):
            with pytest.raises(wire.WireError):
                PROBE.decode(payload[:n]) if n % 2 else wire.decode(payload[:n])


def test_huge_sizes_fail_at_once():
    # Headers that claim 4e9 items or bytes: msgpack bounds them by the buffer length.
    for head in (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff"):
        with pytest.raises(wire.WireError):
            wire.decode(head + b"\x00" * 16)
    with pytest.raises(wire.WireError, match="bytes >"):
        wire.decode(b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1))


def test_deep_nesting_is_rejected():
    with pytest.raises(wire.WireError):
        wire.decode(b"\x91" * 100_000 + b"\x00")


_HOLE = msgpack.packb("HOLE")


@pytest.mark.parametrize(
    ("type_name", "body"),
    [
        ("Tick", {"step": 1, "sim_time_s": "HOLE"}),
        ("RunEvent", {"sim_time_s": 0.0, "source": "gcu", "kind": "k", "text": "HOLE"}),
        ("ObstacleStates", {"sim_time_s": 0.0, "ids": "HOLE", "shapes": [], "positions_m": None,
                            "velocities_mps": None, "half_sizes_m": None, "yaw_rad": None}),
    ],
)  # fmt: skip
def test_a_deeply_nested_field_is_a_wire_error(type_name, body):
    """~1 KB: a list 900 deep in one field, within msgpack's own limit but deeper than the
    Python stack the type-directed decoder (and the error's repr) would need."""
    envelope = msgpack.packb({"v": wire.SCHEMA_VERSION, "type": type_name, "body": body})
    payload = envelope.replace(_HOLE, b"\x91" * 900 + b"\x00")
    assert len(payload) < 1100
    with pytest.raises(wire.WireError, match="nested too deeply") as info:
        wire.decode(payload)
    assert info.value.field == "payload"


def test_not_bytes():
    with pytest.raises(wire.WireError) as info:
        wire.decode("a string")  # type: ignore[arg-type]
    assert str(info.value) == "payload: must be bytes (got 'str')"
    with pytest.raises(wire.WireError) as info:
        wire.decode(msgpack.packb([1, 2, 3]))
    assert str(info.value) == "payload: must be a map (got [1, 2, 3])"


def test_encoder_refuses_bad_arrays():
    with pytest.raises(wire.WireError, match="not allowed"):
        PROBE.encode(_Probe(np.array([[object()] * 12], dtype=object)))
    with pytest.raises(wire.WireError, match="ndim"):
        PROBE.encode(_Probe(np.zeros((1,) * 5)))


def test_keys():
    keys = wire.Keys("run-1")
    assert keys.uav_state("uav1") == "dcuav/run-1/uav/uav1/state"
    assert keys.uav_id_of("dcuav/run-1/uav/uav7/plan") == "uav7"
    assert keys.uav_id_of("dcuav/run-1/alive/uav/uav7") == "uav7"
    for bad in ("a/b", "*", "", "x" * 65, "a b", "$*"):
        with pytest.raises(wire.WireError):
            wire.Keys(bad)
        with pytest.raises(wire.WireError):
            keys.uav_state(bad)


def test_keys_name_what_they_carry():
    """`Keys.expected_for`: the message classes of each key (the module docstring's table) and
    the UAV a per-UAV key names; a key that carries no messages is refused."""
    keys = wire.Keys("run_1")  # "_" is allowed in a run id (dcuav.common.runtime.launch keeps it)
    assert keys.expected_for(keys.clock) == wire.KeySpec((wire.Tick,))
    assert keys.expected_for(keys.obstacles) == wire.KeySpec((messages.ObstacleStates,))
    assert keys.expected_for(keys.events) == wire.KeySpec((wire.RunEvent,))
    assert keys.expected_for(keys.done) == wire.KeySpec((wire.RunDone,))
    assert keys.expected_for(keys.uav_state("u_2")) == wire.KeySpec((messages.UavState,), "u_2")
    assert keys.expected_for(keys.uav_verdict("u2")) == wire.KeySpec((wire.Turn,), "u2")
    assert keys.expected_for(keys.uav_plan("u2")) == wire.KeySpec((wire.Answer,), "u2")
    refused = [keys.alive_gcu, keys.alive_uav("u2"), keys.root, f"{keys.root}/uav/u2/other",
               "dcuav/other/clock", f"{keys.root}/uav/*/state", f"{keys.root}/clock/x"]  # fmt: skip
    for bad in refused:
        with pytest.raises(wire.WireError, match="not a message key"):
            keys.expected_for(bad)
    spec = keys.expected_for(keys.uav_state("u2"))
    mine = messages.UavState("u2", 0.0, np.zeros(12))
    assert spec.check_sender(mine) is mine
    with pytest.raises(wire.WireError, match="is not the UAV its key names"):
        spec.check_sender(messages.UavState("u1", 0.0, np.zeros(12)))
    done = wire.RunDone(0.0, "x", True, "{}")
    assert keys.expected_for(keys.done).check_sender(done) is done


def test_drop_reasons_stay_few_whatever_arrives():
    """`bus.DropStats` is keyed by field and class of problem (`bus.drop_reason`), never by the
    values or exception text a payload carries, and keeps at most `MAX_REASONS` of them: a
    flood of distinct garbage cannot grow it (nor run.json's dropped_messages)."""
    from dcuav.common.net import bus

    stats = bus.DropStats()
    rng = np.random.default_rng(3)
    for i in range(2000):
        payloads = [
            rng.bytes(int(rng.integers(1, 64))),
            msgpack.packb({"v": wire.SCHEMA_VERSION, "type": f"T{i}", "body": {}}),
            _body(**{f"extra{i}": i}),
            _body(label="x" * (4097 + i)),
            msgpack.packb(
                {"v": wire.SCHEMA_VERSION, "type": "_Probe", "body": {"states": {f"k{i}": 1}}}
            ),  # fmt: skip
            b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1 + i) if i < 2 else b"\xc1",
        ]
        for payload in payloads:
            try:
                PROBE.decode(payload)
            except wire.WireError as exc:
                stats.count(False, bus.drop_reason(exc))
    table = stats.as_dict()["reasons"]
    assert stats.dropped == 6 * 2000 == sum(table.values())
    assert len(table) <= bus.MAX_REASONS + 1
    assert not any(str(n) in r for r in table for n in (1999, 4097 + 1999))
    assert "_Probe: unknown fields" in table and "type: unknown message type" in table
    for i in range(3 * bus.MAX_REASONS):  # a cap even for reasons nobody anticipated
        stats.count(False, f"novel {i}")
        stats.ignore(f"novel {i}")
    assert len(stats.reasons) == bus.MAX_REASONS + 1  # 32 kept apart, plus "other"
    assert len(stats.ignored_reasons) == bus.MAX_REASONS + 1
    assert stats.reasons[bus.OTHER_REASON] > 0 and stats.ignored_reasons[bus.OTHER_REASON] > 0
    assert bus.drop_reason(KeyError("secret 123")) == "KeyError"


def test_names_share_one_pattern():
    from dcuav.common.domain import scenario

    assert wire.NAME_RE is scenario.NAME_RE


# ---------------------------------------------------------------------------------------------
# Fuzzing: arbitrary bytes, and valid payloads with bytes flipped, never raise anything else.


def _decode_or_wire_error(payload: bytes) -> None:
    try:
        msg = wire.decode(payload)
    except wire.WireError:
        return
    assert type(msg) in wire.message_types().values()


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2048))
def test_fuzz_random_bytes(payload):
    _decode_or_wire_error(payload)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(VALID), st.data())
def test_fuzz_mutated_messages(payload, data):
    buf = bytearray(payload)
    flips = data.draw(st.lists(st.integers(0, len(buf) - 1), min_size=1, max_size=8))
    for i in flips:
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    _decode_or_wire_error(bytes(buf[:cut]) if data.draw(st.booleans()) else bytes(buf))


@settings(max_examples=300, deadline=None)
@given(
    st.recursive(
        st.none()
        | st.booleans()
        | st.integers(-(2**63), 2**64 - 1)
        | st.floats()
        | st.text(max_size=20),
        lambda children: (
            st.lists(children, max_size=4)
            | st.dictionaries(st.text(max_size=8), children, max_size=4)
        ),
        max_leaves=20,
    ),
    st.sampled_from(sorted(wire.message_types())),
)
def test_fuzz_structured_bodies(body, type_name):
    payload = msgpack.packb({"v": wire.SCHEMA_VERSION, "type": type_name, "body": body})
    _decode_or_wire_error(payload)


def test_float_fields_accept_ints_and_keep_inf():
    back = wire.round_trip(codec=PROBE, msg=_Probe(np.zeros((1, 12)), speed_mps=math.inf))
    assert back.speed_mps == math.inf


def _wrong_value(value):
    """A value of the wrong wire type for a field that currently holds `value`."""
    return 12345 if isinstance(value, str) else "wrong"


@pytest.mark.parametrize("msg", INSTANCES, ids=lambda m: type(m).__name__)
def test_every_field_rejects_a_wrong_type_by_name(msg):
    payload = wire.encode(msg)
    obj = msgpack.unpackb(payload, raw=False, ext_hook=_keep_ext)
    for name, value in obj["body"].items():
        bad = {**obj, "body": {**obj["body"], name: _wrong_value(value)}}
        with pytest.raises(wire.WireError) as info:
            wire.decode(msgpack.packb(bad, use_bin_type=True))
        assert info.value.field.startswith(f"{type(msg).__name__}.{name}"), str(info.value)


def test_domain_checks_run_at_the_edge():
    """Each field is well-typed, but the message is inconsistent: the dataclass says why."""
    proposal = next(m for m in INSTANCES if isinstance(m, messages.PlanProposal))
    obj = msgpack.unpackb(wire.encode(proposal), raw=False, ext_hook=_keep_ext)
    obj["body"]["leg_ends"] = [10, 5]
    with pytest.raises(wire.WireError, match=r"rejected by PlanProposal: .*leg_ends"):
        wire.decode(msgpack.packb(obj, use_bin_type=True))
    state = next(m for m in INSTANCES if isinstance(m, messages.UavState))
    obj = msgpack.unpackb(wire.encode(state), raw=False, ext_hook=_keep_ext)
    obj["body"]["state"] = _array_ext("<f8", (11,), bytes(88))
    with pytest.raises(wire.WireError, match=r"UavState.state: must have shape \(12\)"):
        wire.decode(msgpack.packb(obj, use_bin_type=True))
    obj["body"]["state"] = _array_ext("<f8", (12,), np.full(12, np.inf).tobytes())
    with pytest.raises(wire.WireError, match="must be finite"):
        wire.decode(msgpack.packb(obj, use_bin_type=True))


def test_an_array_where_a_map_belongs_is_named_as_an_array():
    """The error shows the array (dtype, shape), not the decoder's internal wrapper."""
    payload = msgpack.packb(
        {"v": wire.SCHEMA_VERSION, "type": "Tick", "body": wire._pack_array(np.zeros(2))},
        use_bin_type=True,
    )
    with pytest.raises(wire.WireError, match=r"Tick\.body: must be a map .*array.*\(2,\)"):
        wire.decode(payload)


# ---------------------------------------------------------------------------------------------
# Exact errors, and code that runs only at import (docs/mutation.md: what `make mutation` found).
# An error must name the field, say what is wrong and show the value (the STYLE rule for edge
# validation), so the tests below compare whole messages, not a word of them.
Z3 = np.zeros(3)


def _proposal(**changes):
    good = dict(
        uav_id="u", plan_id=0, sim_time_s=0.0, dt_s=1.0, purpose="goal", target_m=Z3,
        intermediate_goals_m=np.zeros((0, 3)), leg_ends=(2,), states=np.zeros((3, 12)),
        controls=np.zeros((2, 4)),
    )  # fmt: skip
    return messages.PlanProposal(**(good | changes))


def _obstacles(ids=("a",), shapes=("box",), rows=1, t=0.0):
    return messages.ObstacleStates(
        t, ids, shapes, np.zeros((rows, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1)
    )


@pytest.mark.parametrize(
    ("build", "text"),
    [
        (lambda: _obstacles(t=-1.0), "ObstacleStates.sim_time_s: must be >= 0 (got -1.0)"),
        (lambda: _obstacles(ids=("",)),
         "ObstacleStates.ids[0]: must be a non-empty string (got '')"),
        (lambda: _obstacles(shapes=("cube",)),
         "ObstacleStates.shapes[0]: must be one of ['sphere', 'box'] (got 'cube')"),
        (lambda: _obstacles(rows=2), "ObstacleStates.positions_m: must have 1 rows (one per id)"
         " (got array shape=(2, 3) dtype=float64)"),
        (lambda: _obstacles(ids=("a", "b")),
         "ObstacleStates.shapes: must have 2 rows (one per id) (got ('box',))"),
        (lambda: messages.UavState("u", 0.0, np.zeros(12), plan_id=-2),
         "UavState.plan_id: must be an integer >= -1 (got -2)"),
        (lambda: messages.UavState("u", 0.0, np.zeros(12), reached=1),
         "UavState.reached: must be a bool (got 1)"),
        (lambda: messages.UavState("u", math.nan, np.zeros(12)),
         "UavState.sim_time_s: must be finite (got nan)"),
        (lambda: messages.UavState(3, 0.0, np.zeros(12)),
         "UavState.uav_id: must be a non-empty string (got 3)"),
        (lambda: messages.UavState("u", 0.0, np.zeros(11)),
         "UavState.state: must have shape (12,) (got array shape=(11,) dtype=float64)"),
        (lambda: messages.UavState("u", 0.0, [math.inf] * 12),
         "UavState.state: must be finite (got array shape=(12,) dtype=float64)"),
        (lambda: messages.UavState("u", 0.0, "x" * 100),  # a long value is cut to 80 characters
         f"UavState.state: must be a float array (got '{'x' * 76}...)"),
        (lambda: messages.UavState("u", 0.0, "x" * 78),  # 80 with its quotes: shown whole
         f"UavState.state: must be a float array (got '{'x' * 78}')"),
        (lambda: messages.Conflict(0.0, 0, "a", math.nan, Z3, Z3, Z3, Z3),
         "Conflict.clearance_m: must be finite (got nan)"),
        (lambda: messages.Verdict("u", 0, 0.0, "maybe"), "Verdict.decision: must be one of"
         " ['approved', 'intermediate_goals', 'hold', 'continue'] (got 'maybe')"),
        (lambda: messages.Verdict("u", 0, 0.0, "hold"),
         "Verdict.hold_target_m: required for a hold (got None)"),
        (lambda: messages.Verdict("u", 0, 0.0, "intermediate_goals"),
         "Verdict.intermediate_goals_m: required for intermediate_goals"
         " (got array shape=(0, 3) dtype=float64)"),
        (lambda: messages.Verdict("u", 0, 0.0, "approved", reason=3),
         "Verdict.reason: must be a string (got 3)"),
        (lambda: messages.Verdict("u", 0, 0.0, "approved", conflict="c"),
         "Verdict.conflict: must be a Conflict or None (got 'c')"),
        (lambda: messages.Verdict("u", 0, 0.0, "approved", min_clearance_m=math.nan),
         "Verdict.min_clearance_m: must not be NaN (got nan)"),
        (lambda: messages.Verdict("u", 0, 0.0, "approved", attempt=-1),
         "Verdict.attempt: must be an integer >= 0 (got -1)"),
        (lambda: messages.Verdict("u", -2, 0.0, "approved"),
         "Verdict.plan_id: must be an integer >= -1 (got -2)"),
        (lambda: messages.Verdict("u", 0, 0.0, "approved", safe=1),
         "Verdict.safe: must be a bool (got 1)"),
        (lambda: messages.Verdict("u", 0, -1.0, "approved"),
         "Verdict.sim_time_s: must be >= 0 (got -1.0)"),
        (lambda: _proposal(max_residual=-1.0),
         "PlanProposal.max_residual: must be >= 0 (got -1.0)"),
        (lambda: _proposal(max_residual=math.nan),
         "PlanProposal.max_residual: must not be NaN (got nan)"),
        (lambda: _proposal(dt_s=math.inf), "PlanProposal.dt_s: must be finite (got inf)"),
        (lambda: _proposal(dt_s=0.0), "PlanProposal.dt_s: must be > 0 (got 0.0)"),
        (lambda: _proposal(sim_time_s=-1.0), "PlanProposal.sim_time_s: must be >= 0 (got -1.0)"),
        (lambda: _proposal(converged=1), "PlanProposal.converged: must be a bool (got 1)"),
        (lambda: _proposal(feasible=None), "PlanProposal.feasible: must be a bool (got None)"),
        (lambda: _proposal(plan_id=-1), "PlanProposal.plan_id: must be an integer >= 0 (got -1)"),
        (lambda: _proposal(purpose="go"),
         "PlanProposal.purpose: must be one of ['goal', 'hold'] (got 'go')"),
        (lambda: _proposal(states=np.zeros((4, 12))), "PlanProposal.states: must have"
         " len(controls) + 1 = 3 rows (got array shape=(4, 12) dtype=float64)"),
        (lambda: _proposal(leg_ends=(1,)),
         "PlanProposal.leg_ends: must be K+1 increasing ints ending at 2 (got (1,))"),
        (lambda: _proposal(solve_time_s=-0.5),
         "PlanProposal.solve_time_s: must be >= 0 (got -0.5)"),
        (lambda: messages.Conflict(0.0, -1, "a", 0.0, Z3, Z3, Z3, Z3),
         "Conflict.step: must be an integer >= 0 (got -1)"),
        (lambda: messages.Conflict(math.inf, 0, "a", 0.0, Z3, Z3, Z3, Z3),
         "Conflict.sim_time_s: must be finite (got inf)"),
        (lambda: messages.Conflict(0.0, 0, "", 0.0, Z3, Z3, Z3, Z3),
         "Conflict.obstacle_id: must be a non-empty string (got '')"),
        (lambda: messages.Conflict(0.0, True, "a", 0.0, Z3, Z3, Z3, Z3),
         "Conflict.step: must be an integer >= 0 (got True)"),
        (lambda: messages.Conflict(0.0, 0, "a", True, Z3, Z3, Z3, Z3),
         "Conflict.clearance_m: must be a number (got True)"),
    ],
)  # fmt: skip
def test_message_errors_name_the_field_the_problem_and_the_value(build, text):
    with pytest.raises(messages.MessageError) as info:
        build()
    assert str(info.value) == text
    field, _, rest = text.partition(": ")
    assert info.value.field == field
    assert info.value.problem == rest.rpartition(" (got ")[0]


def test_obstacle_states_keep_tuples():
    obstacles = messages.ObstacleStates(
        0.0, ["a"], ["box"], np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1)
    )
    assert obstacles.ids == ("a",) and obstacles.shapes == ("box",)


@pytest.mark.parametrize(
    ("build", "error", "text"),
    [
        (lambda: wire.Keys("a b"), wire.WireError,
         "run: must match [A-Za-z0-9_-]{1,64} (got 'a b')"),
        (lambda: wire.Keys("r").uav_state("a b"), wire.WireError,
         "uav_id: must match [A-Za-z0-9_-]{1,64} (got 'a b')"),
        (lambda: wire.Keys("r").uav_plan("a/b"), wire.WireError,
         "uav_id: must match [A-Za-z0-9_-]{1,64} (got 'a/b')"),
        (lambda: wire.Keys("r").uav_verdict("*"), wire.WireError,
         "uav_id: must match [A-Za-z0-9_-]{1,64} (got '*')"),
        (lambda: wire.Keys("r").alive_uav(""), wire.WireError,
         "uav_id: must match [A-Za-z0-9_-]{1,64} (got '')"),
        (lambda: wire.Keys("r").uav_id_of("dcuav/r/uav/a b/state"), wire.WireError,
         "uav_id: must match [A-Za-z0-9_-]{1,64} (got 'a b')"),
        (lambda: wire.Keys("r").uav_id_of("dcuav/r/alive/uav/a b"), wire.WireError,
         "uav_id: must match [A-Za-z0-9_-]{1,64} (got 'a b')"),
        (lambda: wire.Keys("r").uav_id_of("dcuav/r/clock"), wire.WireError,
         "key: not a UAV key of run 'r' (got 'dcuav/r/clock')"),
        (lambda: wire.Keys("r").uav_id_of("other/r/uav/u1"), wire.WireError,
         "key: not a UAV key of run 'r' (got 'other/r/uav/u1')"),
        (lambda: wire.Keys("r").uav_id_of("dcuav/r/x/y/z"), wire.WireError,
         "key: not a UAV key of run 'r' (got 'dcuav/r/x/y/z')"),
        (lambda: wire.Keys("r").uav_id_of("dcuav/r/alive/uav/u1/x"), wire.WireError,
         "key: not a UAV key of run 'r' (got 'dcuav/r/alive/uav/u1/x')"),
        (lambda: wire.Keys("r").expected_for("dcuav/r/x"), wire.WireError,
         "key: not a message key of run 'r' (got 'dcuav/r/x')"),
        (lambda: wire.KeySpec((messages.UavState,), "u2").check_sender(
            messages.UavState("u1", 0.0, np.zeros(12))), wire.WireError,
         "uav_id: is not the UAV its key names (got 'u1')"),
        (lambda: wire.Turn(uav_id="a b", step=0, round=0, verdict=None), wire.WireError,
         "Turn.uav_id: must match [A-Za-z0-9_-]{1,64} (got 'a b')"),
        (lambda: wire.Turn(uav_id="u", step=0, round=-1, verdict=None), ValueError,
         "Turn.round: must be an int in [0, 2**31), got -1"),
        (lambda: wire.Answer(uav_id="a b", step=0, round=0, proposal=None), wire.WireError,
         "Answer.uav_id: must match [A-Za-z0-9_-]{1,64} (got 'a b')"),
        (lambda: wire.Answer(uav_id="u", step=-1, round=0, proposal=None), ValueError,
         "Answer.step: must be an int in [0, 2**31), got -1"),
        (lambda: wire.Tick(step=2**31, sim_time_s=0.0), ValueError,
         "Tick.step: must be an int in [0, 2**31), got 2147483648"),
        (lambda: wire.Keys("x" * 100), wire.WireError,  # a long value is cut to 80 characters
         f"run: must match [A-Za-z0-9_-]{{1,64}} (got '{'x' * 76}...)"),
        (lambda: wire.Keys("x" * 78), wire.WireError,  # 80 with its quotes: shown whole
         f"run: must match [A-Za-z0-9_-]{{1,64}} (got '{'x' * 78}')"),
        (lambda: wire.Keys("x" * 79), wire.WireError,
         f"run: must match [A-Za-z0-9_-]{{1,64}} (got '{'x' * 76}...)"),
    ],
)  # fmt: skip
def test_wire_errors_name_the_field_the_problem_and_the_value(build, error, text):
    with pytest.raises(error) as info:
        build()
    assert type(info.value) is error
    assert str(info.value) == text


def test_key_edges():
    keys = wire.Keys("r")
    assert keys.uav_id_of("dcuav/r/uav/u1") == "u1"  # four parts: the shortest UAV key
    assert keys.alive_uav("u1") == "dcuav/r/alive/uav/u1"
    assert keys.uav_verdict("u1") == "dcuav/r/uav/u1/verdict"
    assert keys.uav_plan("u1") == "dcuav/r/uav/u1/plan"
    for big in (62, 2**31 - 1):  # the top of [0, 2**31), and 2 * 31 (a slip for 2**31)
        assert wire.Tick(step=big, sim_time_s=0.0).step == big
        assert wire.Turn(uav_id="u", step=big, round=big, verdict=None).round == big


def test_spec_and_shape_build_the_field_metadata():
    """`wire.spec` and `messages._shape` run when a message class is defined (at import),
    where no test sees them: here they are called directly."""
    assert wire.spec() == {"wire": {}}
    full = wire.spec(shape=(None, 12), dtype="<f8", ge=0.0, le=1.0, finite=False, max_len=7)
    assert full == {
        "wire": {"shape": (None, 12), "dtype": "<f8", "ge": 0.0, "le": 1.0, "max_len": 7,
                 "finite": False}
    }  # fmt: skip
    assert wire.spec(finite=True) == {"wire": {"finite": True}}
    assert messages._shape(None, 3) == {"wire": {"shape": (None, 3)}}
    tick = {f.name: f.metadata for f in dataclasses.fields(wire.Tick)}
    assert tick["sim_time_s"] == wire.spec(ge=0.0, finite=True)


def test_to_plain():
    state = messages.UavState("u1", 1.0, np.arange(12.0))
    plain = messages.to_plain({1: [state], "t": (np.float64(2.5), np.int64(3)), "x": None})
    assert plain == {
        "1": [{"type": "UavState", "uav_id": "u1", "sim_time_s": 1.0,
               "state": list(map(float, range(12))), "plan_id": -1, "reached": False,
               "track": None, "wind_mps": None}],
        "t": [2.5, 3],
        "x": None,
    }  # fmt: skip
    assert messages.to_plain([math.inf, -math.inf, math.nan, 1.5]) == ["inf", "-inf", None, 1.5]


# ---------------------------------------------------------------------------------------------
# UavState.wind_mps: a field added after the others (omissible on the wire).
@dataclasses.dataclass(frozen=True)
class _LegacyUavState:
    """UavState as it was before wind_mps (what an older UAV sends, an older GCU decodes)."""

    uav_id: str
    sim_time_s: float
    state: np.ndarray = dataclasses.field(metadata=messages._shape(12))
    plan_id: int = -1
    reached: bool = False
    track: np.ndarray | None = dataclasses.field(
        default=None, metadata=messages._shape(None, 13) | {"optional": True}
    )


_LegacyUavState.__name__ = "UavState"  # the codec names types by their class name
LEGACY = wire.Codec(_LegacyUavState)


def test_a_report_with_its_wind_round_trips():
    msg = _rigid_state(np.random.default_rng(3))
    back = wire.decode(wire.encode(msg), messages.UavState)
    assert wire.fields_equal(msg, back) and back.wind_mps.shape == (9, 3)
    assert back.wind_mps.dtype == np.float64 and not back.wind_mps.flags.writeable
    empty = _rigid_state(np.random.default_rng(3), rows=0)  # a report right after another
    assert wire.round_trip(empty).wind_mps.shape == (0, 3)


def test_old_and_new_reports_decode_both_ways():
    """An old sender's report (no wind_mps key) decodes with wind_mps None; a report without
    wind is the very bytes it was before the field, so an old receiver still decodes it; one
    with wind an old receiver refuses by name (it cannot know the field)."""
    rng = np.random.default_rng(5)
    old = _LegacyUavState("uav1", 2.0, rng.normal(size=12), 1, False, np.zeros((0, 13)))
    payload = LEGACY.encode(old)
    assert b"wind_mps" not in payload
    new = wire.decode(payload, messages.UavState)
    assert new.wind_mps is None and np.array_equal(new.state, old.state)
    assert new.track.shape == (0, 13)
    for kinematic in (messages.UavState("uav1", 1.0, rng.normal(size=12), plan_id=0),
                      messages.UavState("uav2", 0.0, np.zeros(12), reached=True)):  # fmt: skip
        plain = {f.name: getattr(kinematic, f.name) for f in dataclasses.fields(old)}
        assert wire.encode(kinematic) == LEGACY.encode(_LegacyUavState(**plain))
        assert wire.fields_equal(LEGACY.decode(wire.encode(kinematic)), _LegacyUavState(**plain))
    with pytest.raises(wire.WireError, match=r"UavState: unknown fields \['wind_mps'\]"):
        LEGACY.decode(wire.encode(_rigid_state(rng)))


def _state_body(**overrides) -> bytes:
    obj = msgpack.unpackb(wire.encode(_rigid_state(np.random.default_rng(1))), raw=False,
                          ext_hook=_keep_ext)  # fmt: skip
    obj["body"].update(overrides)
    return msgpack.packb(obj, use_bin_type=True)


def _f8(arr) -> msgpack.ExtType:
    arr = np.asarray(arr, dtype="<f8")
    return _array_ext("<f8", arr.shape, arr.tobytes())


_WIND_OK = np.full((9, 3), 0.5)


@pytest.mark.parametrize(
    ("payload", "text"),
    [
        (_state_body(wind_mps=_f8(np.zeros((9, 2)))),
         "UavState.wind_mps: matches none of numpy.ndarray | None (must have shape (N, 3))"),
        (_state_body(wind_mps=_f8(np.zeros(27))), "UavState.wind_mps: matches none of"),
        (_state_body(wind_mps=_array_ext("<i8", (9, 3), bytes(8 * 27))),
         "UavState.wind_mps: matches none of numpy.ndarray | None (must be a float array)"),
        (_state_body(wind_mps=[[0.0] * 3] * 9), "UavState.wind_mps: matches none of"),
        (_state_body(wind_mps="calm"), "UavState.wind_mps: matches none of"),
        (_state_body(wind_mps=_f8(np.zeros((8, 3)))),
         "UavState: rejected by UavState: UavState.wind_mps: must have one row per row of track"
         " (9) (got array shape=(8, 3) dtype=float64)"),
        (_state_body(wind_mps=_f8(np.where(np.eye(9, 3), np.nan, _WIND_OK))),
         "UavState: rejected by UavState: UavState.wind_mps: must be finite"),
        (_state_body(wind_mps=_f8(np.where(np.eye(9, 3), -np.inf, _WIND_OK))),
         "UavState: rejected by UavState: UavState.wind_mps: must be finite"),
        (_state_body(wind_mps=_f8(np.where(np.eye(9, 3), 1e300, _WIND_OK))),
         "UavState: rejected by UavState: UavState.wind_mps: must be within +-1000 m/s"),
        (_state_body(track=None),
         "UavState: rejected by UavState: UavState.wind_mps: needs a track (one row per sample)"),
    ],
)  # fmt: skip
def test_a_malformed_wind_is_refused_at_the_edge_by_name(payload, text):
    """What a receiver (the GCU, the logger) gets for a bad wind: a WireError naming
    UavState.wind_mps, the ValueError its bus drops and counts (`bus.drop_reason`)."""
    with pytest.raises(wire.WireError) as info:
        wire.decode(payload, messages.UavState)
    assert str(info.value).startswith(text), str(info.value)
    assert len(str(info.value)) <= wire.MAX_ERROR_CHARS


@given(st.binary(max_size=8 * 40), st.integers(0, 12), st.integers(0, 4))
@settings(max_examples=200, deadline=None)
def test_any_wind_array_decodes_or_is_a_wire_error(raw, rows, cols):
    """Whatever the UAV sends as wind_mps: a valid report or a WireError, nothing else."""
    raw = raw[: 8 * rows * cols].ljust(8 * rows * cols, b"\0")
    try:
        msg = wire.decode(_state_body(wind_mps=_array_ext("<f8", (rows, cols), raw)))
    except wire.WireError:
        return
    assert msg.wind_mps.shape == (9, 3) and np.all(np.abs(msg.wind_mps) <= 1000)


def test_messages_refuse_a_wind_that_does_not_fit_the_track():
    rng = np.random.default_rng(2)
    with pytest.raises(messages.MessageError) as info:
        messages.UavState("u", 0.0, np.zeros(12), wind_mps=np.zeros((0, 3)))
    assert info.value.field == "UavState.wind_mps" and "needs a track" in str(info.value)
    with pytest.raises(messages.MessageError, match=r"UavState.wind_mps: must have shape \(N, 3\)"):
        _rigid_state(rng, wind_mps=np.zeros(3))
    with pytest.raises(messages.MessageError, match="UavState.wind_mps: must be a float array"):
        _rigid_state(rng, wind_mps="gusty")
    edge = _rigid_state(rng, wind_mps=np.full((9, 3), -messages.WIND_LIMIT_MPS))
    assert np.all(edge.wind_mps == -1000.0)  # the limit itself is allowed


def test_an_omissible_field_must_default_to_none():
    @dataclasses.dataclass(frozen=True)
    class _Bad:
        x: np.ndarray | None = dataclasses.field(
            default_factory=lambda: np.zeros(3), metadata=wire.spec(omissible=True)
        )

    @dataclasses.dataclass(frozen=True)
    class _NotNullable:
        x: float = dataclasses.field(default=0.0, metadata=wire.spec(omissible=True))

    for cls in (_Bad, _NotNullable):
        with pytest.raises(TypeError, match="an omissible field must default to None"):
            wire.Codec(cls)
    assert wire.spec(omissible=True) == {"wire": {"omissible": True}}


def test_fields_equal():
    a = messages.UavState("u1", 1.0, np.arange(12.0))
    assert wire.fields_equal(a, messages.UavState("u1", 1.0, np.arange(12.0)))
    assert not wire.fields_equal(a, messages.UavState("u2", 1.0, np.arange(12.0)))
    assert not wire.fields_equal(a, messages.UavState("u1", 1.0, np.arange(12.0) + 1))
    assert not wire.fields_equal(np.zeros(2), np.zeros(3))
    assert not wire.fields_equal(np.zeros(2), np.zeros(2, dtype=np.float32))
    assert wire.fields_equal(np.full(2, np.nan), np.full(2, np.nan))
    assert wire.fields_equal([1, (2.0, "a")], [1, (2.0, "a")])
    assert not wire.fields_equal([1, 2], [1, 2, 3])
    assert not wire.fields_equal([1, 2], [1, 3])
    assert not wire.fields_equal([1], (1,))
    assert wire.fields_equal({"a": [1]}, {"a": [1]})
    assert not wire.fields_equal({"a": 1}, {"b": 1})
    assert not wire.fields_equal({"a": 1}, {"a": 2})
    assert wire.fields_equal(math.nan, math.nan)
    assert not wire.fields_equal(math.nan, 1.0)
    assert not wire.fields_equal(1.0, 2.0)


class _Colour(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclasses.dataclass(frozen=True)
class _Mixed:
    """Every kind of type hint the codec supports, for the codec's own tests."""

    number: float | str = 0.0
    whole: int | str = 0
    items: tuple[int, ...] | str = ()
    pair: tuple[float, str] = (1.0, "a")
    table: dict[str, int] | str = dataclasses.field(default_factory=dict)
    names: list[str] = dataclasses.field(default_factory=list)
    choice: typing.Literal["a", "b"] | int = "a"
    colour: _Colour = _Colour.RED
    anything: typing.Any = None
    nested: _Probe | None = None
    nothing: None = None
    probe: _Probe = dataclasses.field(default_factory=lambda: _Probe(np.zeros((1, 12))))
    short: str = dataclasses.field(default="", metadata=wire.spec(max_len=3))
    floats: list[float] = dataclasses.field(default_factory=list)
    scores: dict[str, int] = dataclasses.field(default_factory=dict)
    fraction: float = dataclasses.field(default=0.5, metadata=wire.spec(le=1.0, finite=True))
    counts: np.ndarray = dataclasses.field(
        default_factory=lambda: np.arange(2, dtype="<i8"), metadata=wire.spec(dtype="<i8")
    )


def _mixed_body(codec, **fields):
    obj = msgpack.unpackb(codec.encode(_Mixed(**fields)), raw=False, ext_hook=_keep_ext)
    return obj["body"]


def test_unions_encode_as_their_first_matching_member():
    codec = wire.Codec(_Mixed, _Probe)
    body = _mixed_body(
        codec, number=2, whole=np.int64(4), items=(1, 2), table={"k": 1}, choice=3,
        names=["x"], colour=_Colour.BLUE, anything={"a": [np.float64(1.5)]}, floats=[1, 2],
    )  # fmt: skip
    assert body == {
        "number": 2.0, "whole": 4, "items": [1, 2], "pair": [1, "a"], "table": {"k": 1},
        "names": ["x"], "choice": 3, "colour": "blue", "anything": {"a": [1.5]}, "nested": None,
        "nothing": None, "probe": body["probe"], "short": "", "counts": body["counts"],
        "floats": [1.0, 2.0], "scores": {}, "fraction": 0.5,
    }  # fmt: skip
    assert [type(x) for x in body["floats"]] == [float, float]
    assert body["probe"]["type"] == "_Probe" and isinstance(body["counts"], msgpack.ExtType)
    assert type(body["number"]) is float and type(body["pair"][0]) is float
    text = _mixed_body(codec, number="n", whole="w", items="i", table="t", choice="b")
    assert [text[k] for k in ("number", "whole", "items", "table", "choice")] == list("nwitb")
    with pytest.raises(wire.WireError) as info:
        codec.encode(_Mixed(whole=True))  # a bool is no int on the wire
    hint = typing.get_type_hints(_Mixed)["whole"]
    assert str(info.value) == f"_Mixed.whole: value does not match {hint} (got True)"
    with pytest.raises(wire.WireError) as info:
        codec.encode(_Mixed(number=True))
    assert info.value.field == "_Mixed.number"
    with pytest.raises(wire.WireError) as info:
        codec.encode(_Mixed(pair=(1, "a", 2)))
    assert str(info.value) == "_Mixed.pair: must have 2 items (got (1, 'a', 2))"
    with pytest.raises(wire.WireError) as info:
        codec.encode(_Mixed(names=["a", object()]))
    assert str(info.value).startswith("_Mixed.names[1]: cannot encode a object")
    inner = _mixed_body(codec, anything=_Probe(np.zeros((1, 12))))["anything"]
    assert inner["type"] == "_Probe" and set(inner["body"]) == set(_body_fields(_Probe))
    with pytest.raises(wire.WireError) as info:
        codec.encode(_Mixed(anything=2**70))  # msgpack has no such integer
    assert str(info.value).startswith("_Mixed: cannot pack (OverflowError: ")


def test_every_kind_of_hint_decodes_back():
    codec = wire.Codec(_Mixed, _Probe)
    for msg in (
        _Mixed(),
        _Mixed(number=1.5, whole=-3, items=(4, 5), pair=(9, "z"), table={"a": 1, "b": 2},
               names=["p", "q"], choice="b", colour=_Colour.BLUE, anything=[1, "x", None],
               nested=_Probe(np.ones((1, 12)))),
        _Mixed(number="s", whole="t", items="u", table="v", choice=7, anything=b"\x00\xff"),
    ):  # fmt: skip
        back = codec.decode(codec.encode(msg), _Mixed)
        assert codec.encode(back) == codec.encode(msg)
        assert type(back.items) is type(msg.items) and type(back.pair) is tuple
        assert type(back.names) is list and back.colour is msg.colour


def _mixed_payload(**body) -> bytes:
    good = msgpack.unpackb(wire.Codec(_Mixed, _Probe).encode(_Mixed()), raw=False)
    good["body"].update(body)
    return msgpack.packb(good, use_bin_type=True)


@pytest.mark.parametrize(
    ("body", "text"),
    [
        ({"number": None}, "_Mixed.number: must not be null"),
        ({"number": [1]}, "_Mixed.number: matches none of {hint} (must be a number; must be"
         " a string) (got [1])"),
        ({"choice": "c"}, "_Mixed.choice: matches none of {hint} (must be"
         " one of ['a', 'b']; must be an int) (got 'c')"),
        ({"choice": True}, "_Mixed.choice: matches none of {hint} (must"
         " be one of ['a', 'b']; must be an int) (got True)"),
        ({"pair": [1]}, "_Mixed.pair: must have 2 items, has 1"),
        ({"pair": "ab"}, "_Mixed.pair: must be a list (got 'ab')"),
        ({"pair": [1, 2]}, "_Mixed.pair[1]: must be a string (got 2)"),
        ({"names": "ab"}, "_Mixed.names: must be a list (got 'ab')"),
        ({"names": ["a", 1]}, "_Mixed.names[1]: must be a string (got 1)"),
        ({"items": [1, "x"]}, "_Mixed.items: matches none of {hint} (must be an"
         " int; must be a string) (got [1, 'x'])"),
        ({"table": {"a": "x"}}, "_Mixed.table: matches none of {hint} (must be an"
         " int; must be a string) (got {'a': 'x'})"),
        ({"table": [1]}, "_Mixed.table: matches none of {hint} (must be a map; must"
         " be a string) (got [1])"),
        ({"colour": "green"}, "_Mixed.colour: not a _Colour (got 'green')"),
        ({"colour": [1]}, "_Mixed.colour: not a _Colour (got [1])"),
        ({"nested": {"type": "_Mixed", "body": {}}}, "_Mixed.nested: matches none of {hint}"
         " (expected a _Probe) (got {'type': '_Mixed', 'body': {}})"),
        ({"nested": {"body": {}}}, "_Mixed.nested: matches none of {hint} (must be a map"
         " with type and body) (got {'body': {}})"),
        ({"nothing": 1}, "_Mixed.nothing: must be null (got 1)"),
        ({"short": "abcd"}, "_Mixed.short: longer than 3 characters"),
        ({"scores": [1]}, "_Mixed.scores: must be a map (got [1])"),
        ({"fraction": 1.5}, "_Mixed.fraction: must be <= 1.0 (got 1.5)"),
        ({"fraction": -math.inf}, "_Mixed.fraction: must be finite (got -inf)"),
        ({"fraction": math.nan}, "_Mixed.fraction: must not be NaN (got nan)"),
        ({"probe": {"type": "Nope", "body": {}}}, "_Mixed.probe.type: unknown message type"
         " (got 'Nope')"),
        ({"scores": {"a": "x"}}, "_Mixed.scores['a']: must be an int (got 'x')"),
        ({"probe": {"type": "_Mixed", "body": {}}},
         "_Mixed.probe: expected a _Probe (got '_Mixed')"),
        ({"short": 4}, "_Mixed.short: must be a string (got 4)"),
        ({"counts": _array_ext("<f8", (2,), bytes(16))},
         "_Mixed.counts: must have dtype <i8 (got array dtype=float64 shape=(2,))"),
        ({"counts": [1, 2]}, "_Mixed.counts: must be an array (got [1, 2])"),
        ({"whole": 1.5}, "_Mixed.whole: matches none of {hint} (must be an int; must be a"
         " string) (got 1.5)"),
        ({"probe": {"type": "_Probe", "body": {"states": _array_ext("<i8", (1, 12), bytes(96)),
          "count": True, "speed_mps": "x", "label": "x", "mode": "a", "maybe": None}}},
         "_Mixed.probe.states: must be a float array (got array dtype=int64 shape=(1, 12))"),
        ({"probe": {"type": "_Probe", "body": {"states": _array_ext("<f8", (1, 11), bytes(88)),
          "count": 1, "speed_mps": 0.0, "label": "x", "mode": "a", "maybe": None}}},
         "_Mixed.probe.states: must have shape (N, 12) (got array dtype=float64 shape=(1, 11))"),
        ({"probe": {"type": "_Probe", "body": {"states": _array_ext("<f8", (1, 12), bytes(96)),
          "count": True, "speed_mps": 0.0, "label": "x", "mode": "a", "maybe": None}}},
         "_Mixed.probe.count: must be an int (got True)"),
        ({"probe": {"type": "_Probe", "body": {"states": _array_ext("<f8", (1, 12), bytes(96)),
          "count": 1, "speed_mps": "x", "label": "x", "mode": "a", "maybe": None}}},
         "_Mixed.probe.speed_mps: must be a number (got 'x')"),
        ({"probe": 5}, "_Mixed.probe: must be a map with type and body (got 5)"),
    ],
)  # fmt: skip
def test_every_kind_of_hint_rejects_by_name(body, text):
    (name,) = body
    hint = typing.get_type_hints(_Mixed)[name]  # as Python spells it
    with pytest.raises(wire.WireError) as info:
        wire.Codec(_Mixed, _Probe).decode(_mixed_payload(**body))
    assert str(info.value) == text.replace("{hint}", str(hint))


def _outcome(codec: wire.Codec, payload: bytes):
    try:
        msg = codec.decode(payload)
    except wire.WireError as exc:
        return ("error", str(exc))
    return ("message", codec.encode(msg))


def _corpus() -> list[bytes]:
    """Valid payloads of every runtime message, each field of each replaced by values of other
    kinds, and bytes flipped at random (seeded)."""
    rng = np.random.default_rng(13)
    out = list(VALID)
    others = ("wrong", 12345, -1, 1.5, None, True, [], [1, "a"], {}, {"type": "Tick", "body": {}})
    for payload in VALID:
        obj = msgpack.unpackb(payload, raw=False, ext_hook=_keep_ext)
        for name in obj["body"]:
            for value in others:
                bad = {**obj, "body": {**obj["body"], name: value}}
                out.append(msgpack.packb(bad, use_bin_type=True))
        for _ in range(40):
            flipped = bytearray(payload)
            flipped[int(rng.integers(len(flipped)))] = int(rng.integers(256))
            out.append(bytes(flipped))
    return out


def test_a_codec_built_now_decodes_like_the_runtime_codec():
    """How a codec decodes is built when it is constructed (`Codec._build_plan`,
    `Codec._converter`): the shared `CODEC` is built at import. A codec built here must give
    the same message, or the same error, for every payload of a varied corpus."""
    fresh = wire.Codec(*wire.message_types().values())
    assert fresh.types == wire.message_types()
    for payload in _corpus():
        assert _outcome(fresh, payload) == _outcome(wire.CODEC, payload), payload


def test_a_codec_refuses_what_is_not_a_message_class():
    with pytest.raises(TypeError, match="is not a dataclass type"):
        wire.Codec(int)
    with pytest.raises(TypeError, match="is not a dataclass type"):
        wire.Codec(_Probe(np.zeros((1, 12))))  # an instance, not a type
    twin = dataclasses.make_dataclass("_Probe", [("x", int)])
    with pytest.raises(TypeError, match="two message classes named _Probe"):
        wire.Codec(_Probe, twin)
    assert wire.Codec(_Probe, _Probe).types == {"_Probe": _Probe}


def test_bool_fields_and_what_the_encoder_refuses():
    codec = wire.Codec(_Mixed, _Probe, messages.UavState)
    state = msgpack.unpackb(codec.encode(messages.UavState("u", 0.0, np.zeros(12))), raw=False,
                            ext_hook=_keep_ext)  # fmt: skip
    state["body"]["reached"] = 1
    with pytest.raises(wire.WireError) as info:
        codec.decode(msgpack.packb(state, use_bin_type=True))
    assert str(info.value) == "UavState.reached: must be a bool (got 1)"
    with pytest.raises(wire.WireError) as info:
        wire.CODEC.encode(_Probe(np.zeros((1, 12))))
    assert str(info.value) == "_Probe: _Probe is not a registered message type"
    with pytest.raises(wire.WireError) as info:
        codec.encode(_Mixed(anything=object()))
    assert str(info.value).startswith("_Mixed.anything: cannot encode a object (got <object")
    big = _Probe(np.zeros((wire.MAX_PAYLOAD_BYTES // 96 + 1, 12)))
    with pytest.raises(wire.WireError) as info:
        PROBE.encode(big)
    assert re.fullmatch(r"_Probe: payload of \d+ bytes is too large", str(info.value))
    for arr, text in (
        (np.array([[object()] * 12], dtype=object), "array: dtype |O is not allowed"),
        (np.zeros((1,) * 5), "array: ndim 5 > 4"),
    ):
        with pytest.raises(wire.WireError) as info:
            PROBE.encode(_Probe(arr))
        assert str(info.value).startswith(text), str(info.value)


@dataclasses.dataclass(frozen=True)
class _Odd:
    blob: bytes = b""


def test_a_field_type_the_codec_cannot_decode_is_named():
    codec = wire.Codec(_Odd)
    with pytest.raises(wire.WireError) as info:
        codec.decode(codec.encode(_Odd(b"x")))
    assert str(info.value) == "_Odd.blob: unsupported field type bytes"


def test_proposal_fields_are_normalised():
    p = _proposal(leg_ends=[np.int64(2)], max_residual=math.inf)
    assert p.leg_ends == (2,) and type(p.leg_ends) is tuple and type(p.leg_ends[0]) is int
    assert p.max_residual == math.inf  # a residual may be infinite (a failed solve), not NaN


def test_payload_size_limit_and_the_type_a_key_expects():
    at_limit = b"\x00" * wire.MAX_PAYLOAD_BYTES  # the limit itself passes the size check
    with pytest.raises(wire.WireError) as info:
        wire.decode(at_limit)
    assert not str(info.value).startswith("payload: 16777216 bytes")
    with pytest.raises(wire.WireError) as info:
        wire.decode(at_limit + b"\x00")
    assert str(info.value) == f"payload: {wire.MAX_PAYLOAD_BYTES + 1} bytes > 16777216"
    tick = wire.encode(wire.Tick(step=1, sim_time_s=1.0))
    with pytest.raises(wire.WireError) as info:
        wire.decode(tick, (wire.RunDone, messages.UavState))
    assert str(info.value) == "type: expected RunDone or UavState on this key (got 'Tick')"


def _body_fields(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


@pytest.mark.parametrize(
    ("payload", "text"),
    [
        (_body(states=_array_ext("|O", (2, 12), bytes(8 * 24))),
         "array.dtype: not one of ['<f4', '<f8', '<i4', '<i8', '|b1', '|u1'] (got '|O')"),
        (_body(states=_array_ext("<f8", (1,) * 5, bytes(8))),
         "array.shape: must be a list of at most 4 ints (got [1, 1, 1, 1, 1])"),
        (_body(states=_array_ext("<f8", (-1, 12), b"")),
         "array.shape: dimensions must be ints in [0, 2**31) (got [-1, 12])"),
        (msgpack.packb({"v": 2, "type": "Tick", "body": {}}),
         "v: unsupported schema version (this end speaks 1) (got 2)"),
        (msgpack.packb({"v": 1, "type": "Tick"}),
         "payload: keys must be exactly v, type, body (got ['type', 'v'])"),
        (_body(states=msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb([1]))),
         "array: header must be [dtype, shape] (got [1])"),
        (_body(states=_array_ext("<f8", (2**31, 0), b"")),
         "array.shape: dimensions must be ints in [0, 2**31) (got [2147483648, 0])"),
    ],
)  # fmt: skip
def test_array_and_envelope_errors_in_full(payload, text):
    with pytest.raises(wire.WireError) as info:
        PROBE.decode(payload)
    assert str(info.value) == text


# ---------------------------------------------------------------------------------------------
# Bounded decoding (wire module docstring, "Bounds"): whatever a payload of at most
# MAX_PAYLOAD_BYTES holds, rejecting it costs little time and memory, and its error is short.
_N = wire.MAX_PAYLOAD_BYTES
_MAX_TEXT = 1000  # the longest error text the issue accepts (wire.MAX_ERROR_CHARS is that)
_EMPTY_ARRAY_EXT = b"\xc7\x07\x01" + msgpack.packb(["<f8", [0]])  # ext 8: a (0,) float array


def _array32(n: int) -> bytes:
    return b"\xdd" + n.to_bytes(4, "big")


def _map32(n: int) -> bytes:
    return b"\xdf" + n.to_bytes(4, "big")


def _ext32(data: bytes) -> bytes:
    """An array ext (msgpack ext 32) of `data`: its header, then its raw bytes."""
    return b"\xc9" + len(data).to_bytes(4, "big") + bytes([wire.ARRAY_EXT]) + data


def _filled(unit: bytes, room: int = _N) -> bytes:
    """An array of as many copies of the msgpack value `unit` as fit in `room` bytes."""
    k = (room - 5) // len(unit)
    return _array32(k) + unit * k


def _distinct_pairs(k: int) -> bytes:
    """k map entries ``"<4 chars>": nil`` with distinct keys (6 bytes each)."""
    alphabet = np.frombuffer(
        b"0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ", "u1"
    )
    i = np.arange(k)
    rows = np.empty((k, 6), dtype=np.uint8)
    rows[:, 0], rows[:, 5] = 0xA4, 0xC0  # fixstr of 4, nil
    for j in range(4):
        rows[:, 1 + j] = alphabet[(i // 62**j) % 62]
    return rows.tobytes()


def _envelope(type_name: str, body: dict, hole: bytes) -> bytes:
    """A valid envelope whose field holding the string "HOLE" holds the raw msgpack `hole`."""
    return msgpack.packb({"v": wire.SCHEMA_VERSION, "type": type_name, "body": body}).replace(
        msgpack.packb("HOLE"), hole
    )


def _big_float32_plan() -> bytes:
    """A PlanProposal of 16 MiB of float32 states and controls that disagree in length: the
    largest arrays a payload can hold, each converted to float64 before the check fails."""
    rows = (_N - 2000) // 64 - 1  # 48 bytes of states and 16 of controls a row, 2 KB for the rest
    proposal = messages.PlanProposal(
        "u1", 0, 0.0, 1.0, "goal", np.zeros(3), np.zeros((0, 3)), (1,), np.zeros((2, 12)),
        np.zeros((1, 4)),
    )  # fmt: skip
    obj = msgpack.unpackb(wire.encode(proposal), ext_hook=lambda c, d: msgpack.ExtType(c, d))
    obj["body"]["leg_ends"] = [rows]
    obj["body"]["states"] = wire._pack_array(np.zeros((rows + 1, 12), np.float32))
    obj["body"]["controls"] = wire._pack_array(np.zeros((rows + 5, 4), np.float32))
    return msgpack.packb(obj)


_OBSTACLES_BODY = {
    "sim_time_s": 0.0, "ids": "HOLE", "shapes": ["box"],
    **{name: wire._pack_array(np.zeros((1, 3))) for name in
       ("positions_m", "velocities_mps", "half_sizes_m")},
    "yaw_rad": wire._pack_array(np.zeros(1)),
}  # fmt: skip

# Each payload is at most MAX_PAYLOAD_BYTES. "before" is what the decoder before these bounds
# did with it on this machine (CPU s, peak MB above the payload): the gap each case closes.
ADVERSARIAL = {
    # the payload: 16 M empty maps (before: 24 s, 2.4 GB; "most of it builds the error")
    "empty maps": lambda: b"\xdd" + (16777200).to_bytes(4, "big") + b"\x80" * 16777200,
    "nils": lambda: _filled(b"\xc0"),  # before: 5.4 s, 350 MB
    "tiny strings": lambda: _filled(b"\xa2ab"),  # before: 2.7 s, 460 MB
    "floats": lambda: _filled(b"\xcb" + bytes(8)),  # before: 0.7 s, 94 MB
    "timestamps": lambda: _filled(b"\xd6\xff" + bytes(4)),  # before: 4.3 s, 270 MB
    "arrays of 65535 ints": lambda: b"\xdc\x00\xff" + (b"\xdc\xff\xff" + b"\x01" * 65535) * 255,
    # 1000 nested headers that each declare 65535 items, never delivered (before: 180 MB)
    "declared lengths": lambda: b"\xdc\xff\xff" * 1000 + b"\xc0" * (_N - 3000),
    "3 M distinct keys": lambda: _map32((_N - 5) // 6) + _distinct_pairs((_N - 5) // 6),
    # a Tick with 2.8 M unknown fields (before: 9.7 s, 600 MB and a 22 MB error text)
    "unknown fields": lambda: (
        b"\x83\xa1v\x01\xa4type\xa4Tick\xa4body"
        + _map32((_N - 100) // 6)
        + _distinct_pairs((_N - 100) // 6)
    ),
    "1.6 M empty arrays": lambda: _filled(_EMPTY_ARRAY_EXT),  # before: 42 s, 400 MB
    # an array whose [dtype, shape] header is a 16 MiB list (before: 2.3 s, 210 MB)
    "16 MiB array header": lambda: _ext32(b"\x92\xa3<f8" + _array32(_N - 100) + bytes(_N - 100)),
    "lying shape": lambda: _ext32(msgpack.packb(["<f8", [2**31 - 1] * 4]) + bytes(_N - 100)),
    "16 MiB string": lambda: b"\xdb" + (_N - 5).to_bytes(4, "big") + b"\x00" * (_N - 5),
    "16 MiB map key": lambda: (  # before: 0.36 s, 144 MB (the repr of the key)
        b"\x81\xdb" + (_N - 8).to_bytes(4, "big") + b"\x01" * (_N - 8) + b"\xc0"
    ),
    "16 MiB float32 plan": _big_float32_plan,  # before: 0.1 s, 81 MB
    # the most work within the bounds: 32 k obstacle ids, each checked twice by type
    "32 k obstacle ids": lambda: _envelope(
        "ObstacleStates", _OBSTACLES_BODY, b"\xdc\x7d\x00" + b"\xa1a" * 32000
    ),
}

# The child decodes one payload from stdin and reports its CPU time and memory. Memory is the
# child's peak RSS above its RSS before decoding: msgpack and numpy allocate in C, which
# tracemalloc does not see. Linux resets the peak (VmHWM) on writing 5 to clear_refs; where
# that is refused, ru_maxrss (the peak so far) is the baseline, which can only undercount.
_CHILD = r"""
import json, re, resource, sys, time
from dcuav.common.net import wire
def kib(field):
    return int(re.search(field + r":\s+(\d+)", open("/proc/self/status").read()).group(1))
data = sys.stdin.buffer.read()
wire.decode(wire.encode(wire.Tick(step=1, sim_time_s=1.0)))  # warm: every lazy import done
try:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    how, before = "VmHWM", kib("VmRSS")
except OSError:
    how, before = "ru_maxrss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
wall, cpu = time.perf_counter(), time.process_time()
try:
    wire.decode(data)
    error, text = None, ""
except Exception as exc:
    error, text = type(exc).__name__, str(exc)
wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
peak = kib("VmHWM") if how == "VmHWM" else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"error": error, "text": text[:2000], "text_len": len(text), "how": how,
                  "cpu_s": cpu, "wall_s": wall, "extra_mb": (peak - before) / 1024}))
"""


@pytest.mark.parametrize("name", sorted(ADVERSARIAL))
def test_any_16_mib_payload_is_rejected_fast_and_small(name):
    payload = ADVERSARIAL[name]()
    assert len(payload) <= wire.MAX_PAYLOAD_BYTES
    out = subprocess.run(
        [sys.executable, "-c", _CHILD],
        input=payload,
        capture_output=True,
        timeout=120,  # a bound on the test itself: the decoder before the bounds took up to 42 s
        check=True,
    )
    got = json.loads(out.stdout)
    assert got["error"] == "WireError", got
    # Measured: at most 0.15 s CPU (the float32 plan; 0.06 s for the ids) on this 2-core shared
    # machine; 1 s is the "well under a second" with room for a slower or busy one
    # (CPU time, not wall time, so that waiting for a core under load does not count).
    assert got["cpu_s"] < 1.0, got
    # Measured: at most 65 MB (the float32 plan: its float64 arrays and messages' own copy);
    # the bound is ~100 MB.
    assert got["extra_mb"] < 100, got
    assert got["text_len"] <= _MAX_TEXT and "\n" not in got["text"], got


def test_the_bounds_of_decoding_at_their_limits():
    """Each bound of `wire._scan` holds at its value and rejects one beyond it by name."""

    def problem(payload: bytes) -> str:
        with pytest.raises(wire.WireError) as info:
            wire.decode(payload)
        return str(info.value)

    at, beyond = wire.MAX_ITEMS, wire.MAX_ITEMS + 1
    assert problem(_array32(at) + b"\xc0" * at).startswith("payload: must be a map")
    assert problem(_array32(beyond) + b"\xc0" * beyond) == "payload: more than 65536 values"
    pairs = _distinct_pairs(at // 2 + 1)
    assert problem(_map32(at // 2) + pairs[:-6]).startswith("payload: keys must be exactly")
    assert problem(_map32(at // 2 + 1) + pairs) == "payload: more than 65536 values"
    for head in (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff"):  # declared, not delivered
        assert problem(head) == "payload: more than 65536 values"
    depth = wire.MAX_DEPTH
    assert problem(b"\x91" * (depth - 1) + b"\x90").startswith("payload: must be a map")
    assert problem(b"\x91" * depth + b"\x90") == "payload: nested too deeply (more than 32 levels)"
    arrays = wire.MAX_ARRAYS
    assert problem(b"\xdc" + arrays.to_bytes(2, "big") + _EMPTY_ARRAY_EXT * arrays).startswith(
        "payload: must be a map (got [array([], dtype=float64), "
    )
    many = b"\xdc" + (arrays + 1).to_bytes(2, "big") + _EMPTY_ARRAY_EXT * (arrays + 1)
    assert problem(many) == "payload: more than 1024 arrays"
    assert problem(b"\xd6\xff" + bytes(4)) == "ext: unknown msgpack ext type -1"  # a timestamp
    assert problem(b"\x91\xc7\x00\x02") == "ext: unknown msgpack ext type 2"
    assert problem(b"\x92\x01\xc1") == "payload: not msgpack (byte 0xc1 at 2)"
    for head in (b"\xdb\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff", b"\xc9\xff\xff\xff\xff\x01"):
        end = len(head) + 16
        assert problem(head + bytes(16)) == f"payload: not msgpack (cut short at byte {end})"
    # an array header is read from its first 64 bytes only: a longer one is unreadable
    nested = msgpack.ExtType(wire.ARRAY_EXT, b"\x91" * 1000 + b"\xc0")
    assert problem(_body(states=nested)) == "array: unreadable header (No more data to unpack.)"
    wide = msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb(["<f8", [2**31] * 12]))  # 66 bytes
    assert problem(_body(states=wide)).startswith("array: unreadable header (")


def _one_value_per_first_byte() -> list[tuple[object, bytes]]:
    """Values packed by msgpack itself whose first bytes are every byte but 0xc1 (unused)."""
    values: list[tuple[object, dict]] = [(i, {}) for i in range(-32, 128)]  # fixints
    values += [({f"k{j}": None for j in range(n)}, {}) for n in range(16)]  # fixmap
    values += [([None] * n, {}) for n in range(16)]  # fixarray
    values += [("a" * n, {}) for n in (*range(32), 40, 256, 65536)]  # fixstr, str 8/16/32
    values += [(v, {}) for v in (None, False, True, 1.5, 200, 60000, 2**32 - 1, 2**40)]
    values += [(v, {}) for v in (-100, -1000, -100000, -(2**40))]  # int 8..64
    values += [(1.5, {"use_single_float": True})]
    values += [(b"x" * n, {"use_bin_type": True}) for n in (1, 256, 65536)]  # bin 8/16/32
    values += [(msgpack.ExtType(1, b"x" * n), {}) for n in (1, 2, 3, 4, 8, 16, 256, 65536)]
    values += [([None] * 65536, {}), ({f"k{j}": None for j in range(65536)}, {})]  # 16/32
    values += [([None] * 16, {}), ({f"k{j}": None for j in range(16)}, {})]
    return [(v, msgpack.packb(v, **kw)) for v, kw in values]


def test_the_scan_reads_every_first_byte_as_msgpack_packs_it():
    """`wire._formats()` (the scan's table, built at import: built here again) against what
    msgpack itself writes: for every first byte, the length of a scalar, string or ext, or
    the count of an array's items or a map's pairs and where they start."""
    table = wire._formats()
    assert table == wire._FORMATS
    examples = _one_value_per_first_byte()
    assert {packed[0] for _, packed in examples} == set(range(256)) - {0xC1}
    for value, packed in examples:
        kind, size, n = table[packed[0]]
        if size:
            n = int.from_bytes(packed[1 : 1 + size], "big")
        if kind == wire._SKIP:
            assert 1 + size + n == len(packed), (packed[:8], table[packed[0]])
        elif kind == wire._EXT:
            assert (packed[1 + size], 1 + size + 1 + n) == (1, len(packed)), packed[:8]
        else:
            assert kind == (wire._ARRAY if isinstance(value, list) else wire._MAP), packed[:8]
            items = value if isinstance(value, list) else [x for kv in value.items() for x in kv]
            assert n == len(value)
            assert packed[1 + size :] == b"".join(msgpack.packb(x) for x in items), packed[:8]
    assert table[0xC1] == (wire._BAD, 0, 0)
    with pytest.raises(msgpack.UnpackException):  # msgpack refuses it too
        msgpack.unpackb(b"\xc1")


@pytest.mark.parametrize(
    ("payload", "text"),
    [
        (b"", "payload: not msgpack (cut short at byte 0)"),
        (b"\xd4", "payload: not msgpack (cut short at byte 1)"),  # fixext: no type byte
        (b"\xc7\x05", "payload: not msgpack (cut short at byte 2)"),  # ext 8: no type byte
        (b"\xd4\x01", "payload: not msgpack (cut short at byte 2)"),  # no data byte
        (b"\x92\xd4\x01", "payload: not msgpack (cut short at byte 3)"),
        (b"\xa5ab", "payload: not msgpack (cut short at byte 3)"),  # a string cut short
        (b"\x92\x01", "payload: not msgpack (cut short at byte 2)"),  # an item missing
        (b"\x92\x90", "payload: not msgpack (cut short at byte 2)"),  # after a nested one
        (b"\x81\xa1a", "payload: not msgpack (cut short at byte 3)"),  # a map value missing
        (b"\xdc\x00", "payload: not msgpack (cut short at byte 2)"),  # a length cut short
        (b"\xd4\x7f\x00", "ext: unknown msgpack ext type 127"),  # type bytes are signed
        (b"\xd4\x80\x00", "ext: unknown msgpack ext type -128"),
        (b"\x91\x90", None),  # the scan passes these: msgpack and the codec judge them
        (b"\xc7\x00\x01", None),
        (b"\x01\x02", None),  # a byte after the value: msgpack's to refuse
    ],
)  # fmt: skip
def test_the_scan_rejects_a_value_cut_short_anywhere(payload, text):
    if text is None:
        assert wire._scan(payload) is None
        with pytest.raises(wire.WireError):
            wire.decode(payload)
        return
    with pytest.raises(wire.WireError) as info:
        wire._scan(payload)
    assert str(info.value) == text
    with pytest.raises(wire.WireError) as info:
        wire.decode(payload)
    assert str(info.value) == text


@dataclasses.dataclass(frozen=True)
class _FloatTable:
    table: dict[str, float]


def test_a_map_of_floats_goes_on_the_wire_as_floats():
    """`_to_wire` converts a map's values by its value hint: an int given for a float goes
    out as a msgpack float (0xcb), not as an int."""
    codec = wire.Codec(_FloatTable)
    payload = codec.encode(_FloatTable({"a": 1, "b": 2.5}))
    table = msgpack.unpackb(payload, raw=False)["body"]["table"]
    assert table == {"a": 1.0, "b": 2.5} and type(table["a"]) is float
    assert b"\xa1a" + msgpack.packb(1.0) in payload  # "a": float 1.0, not int 1


def test_a_map_key_that_is_not_a_string_is_named_with_it():
    """msgpack's strict_map_key lets bytes keys through: the field's converter refuses them
    and shows the key (a codec built here: its converters are made when it is built)."""
    body = {"table": {b"k": ["x"]}}
    payload = msgpack.packb({"v": 1, "type": "_Keyed", "body": body}, use_bin_type=True)
    with pytest.raises(wire.WireError) as info:
        wire.Codec(_Keyed).decode(payload)
    assert str(info.value) == "_Keyed.table: keys must be strings (got b'k')"


def test_bounds_of_number_fields_name_the_value():
    with pytest.raises(wire.WireError) as info:
        wire.decode(wire.encode(wire.Tick(1, -1.0)))
    assert str(info.value) == "Tick.sim_time_s: must be >= 0.0 (got -1.0)"
    with pytest.raises(wire.WireError) as info:
        wire.Codec(_Mixed, _Probe).decode(wire.Codec(_Mixed, _Probe).encode(_Mixed(fraction=1.5)))
    assert str(info.value) == "_Mixed.fraction: must be <= 1.0 (got 1.5)"


def _stack_depth() -> int:
    frame, n = sys._getframe(), 0
    while frame is not None and n < 10_000:  # bounded: a stack is far shorter
        frame, n = frame.f_back, n + 1
    return n


def test_a_stack_too_short_for_the_value_is_a_wire_error():
    """The scan keeps nesting within MAX_DEPTH, so the type-directed decoder runs out of stack
    only when it is called with little stack left: that RecursionError is a WireError too.
    The error for a value 25 lists deep needs a frame per level (its text is built piece by
    piece), the decoder's own error only a few: with the stack cut ever less short (how many
    frames a call takes depends on the interpreter and on tools that wrap functions), decoding
    first fails before it starts, then gives that WireError, and given enough stack the
    value's own error."""
    payload = msgpack.packb({"v": 1, "type": "Tick", "body": {"step": 1, "sim_time_s": "HOLE"}})
    payload = payload.replace(msgpack.packb("HOLE"), b"\x91" * 25 + b"\x00")
    limit = sys.getrecursionlimit()
    outcomes = []
    try:
        for extra in range(4, 400):  # bounded: a few hundred frames are plenty
            try:
                sys.setrecursionlimit(_stack_depth() + extra)  # refused below the depth now
                wire.decode(payload)
                outcomes.append("decoded")
            except RecursionError:
                outcomes.append("no stack")
            except wire.WireError as exc:
                outcomes.append(str(exc))
            finally:
                sys.setrecursionlimit(limit)
            if outcomes[-1].startswith("Tick.sim_time_s"):
                break
    finally:
        sys.setrecursionlimit(limit)
    assert outcomes[-1].startswith("Tick.sim_time_s: must be a number (got [[[[")
    shown = [o for o in outcomes if o != "no stack"]
    assert shown[0] == "payload: nested too deeply", outcomes
    assert set(shown[:-1]) == {"payload: nested too deeply"}, outcomes


@dataclasses.dataclass(frozen=True)
class _Keyed:
    table: dict[str, tuple[str, ...]]


KEYED = wire.Codec(_Keyed)


def test_error_texts_stay_short_whatever_the_value():
    """A WireError quotes at most 80 characters of a value and is at most MAX_ERROR_CHARS long,
    built without walking (or copying) more of the value than it shows."""
    started = time.process_time()
    keys = {f"{i:06d}" + "k" * 400: None for i in range(30_000)}  # 12 MB of unknown field names
    payload = msgpack.packb({"v": 1, "type": "Tick", "body": keys})
    with pytest.raises(wire.WireError) as info:
        wire.decode(payload)
    assert str(info.value).startswith("Tick: unknown fields ['000000kkkk")
    assert len(str(info.value)) <= _MAX_TEXT
    # a 1 MiB map key: every path below it quotes it shortened, not 2000 copies of it
    long_key = "q" * 2**20
    body = {"table": {long_key: ["ok"] * 2000 + [7]}}
    with pytest.raises(wire.WireError) as info:
        KEYED.decode(msgpack.packb({"v": 1, "type": "_Keyed", "body": body}))
    text = str(info.value)
    assert text.startswith("_Keyed.table['qqqq")
    assert text.endswith("...][2000]: must be a string (got 7)")
    assert len(text) <= _MAX_TEXT
    deep: list = []
    for _ in range(100_000):  # deeper than repr() can go (it raised RecursionError)
        deep = [deep]
    error = wire.WireError("x", "y" * 10**6, deep)
    assert str(error) == "x: " + "y" * 697 + "... (got " + "[" * 77 + "...)"
    assert wire.WireError("p" * 10**6, "q").field == "p" * 197 + "..."
    assert wire.MAX_ERROR_CHARS == _MAX_TEXT
    # Measured: ~0.2 s on this 2-core shared machine (mostly msgpack packing the 12 MB); before
    # the bounds the paths alone copied the 1 MiB key 2000 times.
    assert time.process_time() - started < 2.0


def test_error_text_limits_at_their_values():
    """Each cut of a WireError's text at its limit and one past it: the field path at 200
    characters, the problem at MAX_ERROR_CHARS - 300 = 700, the value shown at 80 (a cut
    text ends in "..." within the limit); the whole text then stays within MAX_ERROR_CHARS."""
    assert wire._MAX_PROBLEM_CHARS == 700
    assert wire._clip("x" * 10, 10) == "x" * 10
    assert wire._clip("x" * 11, 10) == "x" * 7 + "..."
    assert wire.WireError("f" * 200, "p").field == "f" * 200
    assert wire.WireError("f" * 201, "p").field == "f" * 197 + "..."
    assert wire.WireError("f", "p" * 700).problem == "p" * 700
    assert wire.WireError("f", "p" * 701).problem == "p" * 697 + "..."
    assert str(wire.WireError("f", "p")) == "f: p"  # no value: nothing shown
    assert str(wire.WireError("f", "p", None)) == "f: p (got None)"
    fits = "a" * 78  # its repr: exactly 80 characters
    assert wire._short_repr(fits) == repr(fits)
    assert wire._short_repr(fits + "a") == repr(fits + "a")[:77] + "..."
    # Pieces that reach exactly 80 characters and go on: still cut, at 77 + "...".
    at_80 = ["a" * 75, 1]  # "[", "'a...a'" (77), ", " (80), "1"
    assert wire._short_repr(at_80) == repr(at_80)[:77] + "..."
    # A long string or bytes is cut before repr: its first 80 characters, then 77 shown.
    for long in ("b" * 10**6, b"b" * 10**6, bytearray(b"b" * 10**6)):
        assert wire._short_repr(long) == repr(long[:80])[:77] + "..."
    assert wire._short_repr({"k": (1,), "j": [(2, 3)]}) == "{'k': (1,), 'j': [(2, 3)]}"
    assert wire._short_repr({}) == "{}"
    assert wire._short_repr(10**5000).startswith("<int: ValueError>")
    worst = wire.WireError("f" * 10**4, "p" * 10**4, "v" * 10**4)
    assert len(str(worst)) == 200 + 2 + 700 + len(" (got ") + 80 + 1 <= wire.MAX_ERROR_CHARS


@pytest.mark.parametrize(
    "value",
    [None, True, 1, -2.5, math.nan, "it's \"quoted\"", b"\x00\xff", [], (), (1,), (1, 2), {},
     {"a": [1, (2,)], "b": {"c": None}}, [[[]]], np.arange(3.0), [np.zeros(2)], "é" * 20,
     {b"k": 1}],
)  # fmt: skip
def test_short_values_are_shown_exactly_as_repr(value):
    shown = wire._short_repr(value)
    if isinstance(value, np.ndarray):
        assert shown == "array dtype=float64 shape=(3,)"
    else:
        assert shown == repr(value)
    long = [value] * 100
    assert wire._short_repr(long) == repr(long)[:77] + "..."


def test_the_largest_messages_of_a_valid_run_are_within_the_bounds():
    """An ObstacleStates of the most obstacles a scenario may have, and a plan with the most
    intermediate goals, decode (the bounds leave room for what a run sends)."""
    from dcuav.common.domain import scenario

    m = scenario.MAX_OBSTACLES
    obstacles = messages.ObstacleStates(
        0.0, tuple(f"obstacle{i:04d}" for i in range(m)), ("box",) * m, np.zeros((m, 3)),
        np.zeros((m, 3)), np.ones((m, 3)), np.zeros(m),
    )  # fmt: skip
    assert wire.fields_equal(wire.round_trip(obstacles), obstacles)
    k = scenario.MAX_INTERMEDIATE_GOALS
    plan = messages.PlanProposal(
        "u1", 0, 0.0, 1.0, "goal", np.zeros(3), np.zeros((k, 3)), tuple(range(1, k + 2)),
        np.zeros((k + 2, 12)), np.zeros((k + 1, 4)),
    )  # fmt: skip
    assert wire.fields_equal(wire.round_trip(plan), plan)


def test_the_end_of_a_run_with_a_thousand_lost_uavs_is_a_valid_message():
    """A 1000-UAV run on a starved machine lost 996 UAVs; its end's reason, naming every one,
    was longer than the wire allows, and every UAV dropped the GCU's `RunDone`. The reason
    now names ten and counts the rest."""
    from dcuav.gcu.sim import _named

    ids = [f"u{i:03d}" for i in range(1000)]
    reason = f"every goal reached but {_named(ids)}'s (lost)"
    assert reason.endswith("u009 and 990 more's (lost)") and len(reason) < wire.MAX_STR_LEN
    done = wire.RunDone(sim_time_s=30.0, reason=reason, ok=False, summary_json="{}")
    assert wire.decode(wire.encode(done), wire.RunDone) == done
    assert _named(ids[:3]) == "u000, u001, u002"
