"""The wire codec: round trips of every message, and malformed input rejected without a crash."""

from __future__ import annotations

import dataclasses
import math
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
    with pytest.raises(wire.WireError, match="must be bytes"):
        wire.decode("a string")  # type: ignore[arg-type]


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
