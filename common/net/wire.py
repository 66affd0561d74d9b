"""The wire format of the Zenoh runtime: key space, envelope, safe arrays, edge validation.

Key space
=========

Every key of one run lives under ``dcuav/<run>/`` (`run` matches ``[A-Za-z0-9_-]{1,64}``, so a
key never contains a wildcard). `Keys` builds them; nothing else spells a key. Each key carries
exactly the message classes listed; anything else arriving there is dropped and counted.

==================================  ================  =========  ===================================
key                                 message           from       meaning
==================================  ================  =========  ===================================
``dcuav/<run>/clock``               `Tick`            GCU        simulated time is now step x dt_s
``dcuav/<run>/obstacles``           `ObstacleStates`  GCU        the known obstacles at that time
``dcuav/<run>/obstacles/observed``  `Observations`    GCU        [sensing]: what its sensors saw
``dcuav/<run>/obstacles/envelopes`` `Envelopes`       GCU        [sensing]: what it believes
``dcuav/<run>/uav/<id>/state``      `UavState`        UAV <id>   its full state at the tick
``dcuav/<run>/uav/<id>/verdict``    `Turn`            GCU        its move: monitoring verdict or
                                                                 None (round 0), then the verdict
                                                                 on its last proposal (rounds 1..)
``dcuav/<run>/uav/<id>/plan``       `Answer`          UAV <id>   a `PlanProposal`, or None
``dcuav/<run>/events``              `RunEvent`        GCU, UAV   the event log (verdicts, holds)
``dcuav/<run>/done``                `RunDone`         GCU        the run ended; the summary
``dcuav/<run>/archive/plans``       `Answer` replies  GCU        queryable: every proposal the
                                                                 GCU received (the logger fills
                                                                 its recording's gaps from it)
``dcuav/<run>/alive/gcu``           token             GCU        the GCU is up (liveliness)
``dcuav/<run>/alive/uav/<id>``      token             UAV <id>   it is up and subscribed
``dcuav/<run>/alive/recorder``      token             logger     it is up and subscribed
==================================  ================  =========  ===================================

One tick, lockstep (the order of `dcuav.gcu.sim.fly`, which both runtimes run, so they give the same
outcome): ``Tick`` -> every ``UavState`` -> (GCU: ``on_state`` in sorted id order, ``done``,
``monitor``) -> ``Turn`` round 0 to every UAV -> every ``Answer`` round 0 (the first proposals
are planned in parallel: they depend on nothing the GCU decides later) -> per UAV in sorted id
order: ``review`` -> ``Turn`` round r -> ``Answer`` round r, until the answer holds no
proposal. Then the next ``Tick`` (the UAVs fly one step). Requests are idempotent: the GCU
resends a request whose answer is late, and a UAV answers a repeated request again.

Envelope
========

Every payload is one msgpack map ``{"v": SCHEMA_VERSION, "type": <class name>, "body": {...}}``.
`body` holds every field of the message dataclass by name (all required, none unknown), but
for the fields declared omissible (``spec(omissible=True)``: fields added to a message after
it was first sent, default None): the encoder leaves one out while it is None and the decoder
takes None for one left out, so a message from a sender that predates the field still
decodes, and one that does not use it is byte for byte what it was before the field (a
receiver that predates it still decodes it; `UavState.wind_mps` is one). A nested message is
again ``{"type": ..., "body": ...}``. Decoding is directed by the type hints of the
dataclass, so each field is checked where it arrives: its Python type, the dtype, ndim and
shape of arrays, the range of bounded numbers, then the dataclass's own ``__post_init__``
checks run. Any failure raises `WireError` naming the field and the value.

Arrays
======

A numpy array travels as msgpack ext type `ARRAY_EXT` whose data is a msgpack header
``[dtype, shape]`` followed by the raw little-endian bytes (C order). Decoding accepts only the
dtypes in `ALLOWED_DTYPES`, at most `MAX_NDIM` dimensions, non-negative dimensions, and requires
``prod(shape) * itemsize == len(raw)``. No pickle anywhere: an object dtype cannot even be
named. Decoded arrays are owned copies, made read-only by the message classes' own checks
(``messages._validate`` clears ``writeable``), exactly like the arrays of the in-process loop.
Nesting deeper than the stack allows (a list 900 deep in any field) is a `WireError` too.

Bounds
======

Decoding costs at most a fixed amount of work and memory whatever the payload holds (how it
is built does not matter): before msgpack builds anything, `_scan` walks the payload's
structure byte by byte without building it and rejects it at the first value beyond a bound:
at most `MAX_PAYLOAD_BYTES` bytes, `MAX_ITEMS` values in all (every value, map key and element
counts, declared lengths count when declared, so a header that claims 4e9 items fails at
once), nesting at most `MAX_DEPTH` deep, at most `MAX_ARRAYS` ext arrays and no other ext type,
an array header within its first `_MAX_HEADER_BYTES` bytes. So the scan reads at most
MAX_ITEMS values, msgpack then builds at most that many objects (plus the bytes of strings
and arrays, which the payload holds), and each later step visits each of them a fixed number
of times. Rejecting any payload took at most 0.15 s of CPU and 65 MB above the payload here
(the worst: 16 MiB of float32 arrays, each made float64 and copied once more by the message's
own checks; the most values, 32 k strings, 0.06 s; a 16 MiB payload of empty maps took 24 s
and 2.4 GB before these bounds), measured by
``tests/test_wire.py::test_any_16_mib_payload_is_rejected_fast_and_small``. Error texts are
bounded too: a `WireError` quotes a value in at most 80 characters, built only as far as
shown, and its whole text is at most `MAX_ERROR_CHARS`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache, cached_property
from typing import Any, Literal

import msgpack
import numpy as np

from dcuav.common.domain import messages
from dcuav.common.domain.scenario import NAME_PATTERN, NAME_RE

SCHEMA_VERSION = messages.SCHEMA_VERSION  # one version for the domain and protocol messages
ARRAY_EXT = 1
ALLOWED_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "|u1", "|b1"})
MAX_NDIM = 4
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
MAX_STR_LEN = 4096
# The work bounds of decoding (module docstring, "Bounds"). The largest message of a valid run
# is an ObstacleStates of scenario.MAX_OBSTACLES obstacles: 2 strings each and ~20 other values,
# ~2 k values; MAX_ITEMS leaves 32 x that, and at ~0.3 us a value the scan of MAX_ITEMS takes
# ~20 ms.
MAX_ITEMS = 1 << 16
MAX_DEPTH = 32  # the deepest message is 6 (a Turn's Verdict's Conflict's body); x5 headroom
MAX_ARRAYS = 1024  # a message carries at most 6 arrays (PlanProposal); ~10 us each to decode
MAX_ERROR_CHARS = 1000  # the longest text of a WireError: field, problem and the value shown
_MAX_FIELD_CHARS = 200  # of which the field path (a path nests at most MAX_DEPTH keys)
_MAX_PROBLEM_CHARS = MAX_ERROR_CHARS - _MAX_FIELD_CHARS - 100  # 100: ": ", " (got <80>)"


class WireError(ValueError):
    """A payload that is not a valid message: names the field (a dotted path) and the value.

    The text is at most `MAX_ERROR_CHARS` long whatever the payload held (`field` and
    `problem` are cut to fit, the value is shown in at most 80 characters).
    """

    def __init__(self, field_path: str, problem: str, value: Any = dataclasses.MISSING):
        self.field = _clip(str(field_path), _MAX_FIELD_CHARS)
        self.problem = _clip(str(problem), _MAX_PROBLEM_CHARS)
        shown = "" if value is dataclasses.MISSING else f" (got {_short_repr(value)})"
        super().__init__(f"{self.field}: {self.problem}{shown}")


def _clip(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to `limit` characters (exactly repr for a value that fits), built
    only as far as it is shown: a decoded value may hold megabytes, or lists 1000 deep."""
    if isinstance(value, _RawArray):
        value = value.array
    if isinstance(value, np.ndarray):
        return f"array dtype={value.dtype} shape={value.shape}"
    pieces, size = [], 0
    for piece in _repr_pieces(value, limit):
        pieces.append(piece)
        size += len(piece)
        if size > limit:
            break
    return _clip("".join(pieces), limit)


def _repr_pieces(value: Any, limit: int):
    """The text of ``repr(value)`` piece by piece (lists, tuples and dicts are walked; every
    piece is at most ~4 x `limit` long, every container yields before it descends)."""
    if isinstance(value, _RawArray):
        value = value.array
    kind = type(value)
    if kind in (list, tuple):
        yield "[" if kind is list else "("
        for i, item in enumerate(value):
            if i:
                yield ", "
            yield from _repr_pieces(item, limit)
        yield "]" if kind is list else ("," if len(value) == 1 else "") + ")"
    elif kind is dict:
        yield "{"
        for i, (key, item) in enumerate(value.items()):
            yield ", " if i else ""
            yield from _repr_pieces(key, limit)
            yield ": "
            yield from _repr_pieces(item, limit)
        yield "}"
    elif isinstance(value, str | bytes | bytearray) and len(value) > limit:
        yield repr(value[:limit])  # cut anyway: the first `limit` characters are enough
    else:
        try:
            yield repr(value)
        except Exception as exc:  # an int beyond the conversion limit, a broken __repr__
            yield f"<{kind.__name__}: {type(exc).__name__}>"


# ---------------------------------------------------------------------------------------------
# Field checks declared on dataclass fields: ``field(metadata=wire.spec(shape=(None, 12)))``.
def spec(
    *,
    shape: tuple[int | None, ...] | None = None,
    dtype: str | None = None,
    ge: float | None = None,
    le: float | None = None,
    finite: bool | None = None,
    max_len: int | None = None,
    omissible: bool | None = None,
) -> dict[str, Any]:
    """Field metadata for extra checks at the edge.

    shape: required array shape (None = any length on that axis); dtype: required array
    dtype (default: any float, cast to float64); ge/le: bounds on a number; finite: reject NaN
    and inf for a number (default for numbers: NaN rejected, inf allowed); max_len: the longest
    string accepted (default `MAX_STR_LEN`); omissible: the field may be left out of a body
    (module docstring, "Envelope"; its default must be None).
    """
    out: dict[str, Any] = {}
    for name, value in (
        ("shape", shape), ("dtype", dtype), ("ge", ge), ("le", le), ("max_len", max_len)
    ):  # fmt: skip
        if value is not None:
            out[name] = value
    for name, flag in (("finite", finite), ("omissible", omissible)):
        if flag is not None:
            out[name] = flag
    return {"wire": out}


# ---------------------------------------------------------------------------------------------
# Key space
def check_name(kind: str, value: str) -> str:
    """A run or UAV id usable as one key chunk: `dcuav.common.domain.scenario.NAME_PATTERN`."""
    if not isinstance(value, str) or not NAME_RE.fullmatch(value):
        raise WireError(kind, f"must match {NAME_PATTERN}", value)
    return value


@dataclass(frozen=True)
class KeySpec:
    """What one message key may carry: the message classes, and the UAV id the key names
    (None for a key of the whole run). See `Keys.expected_for`."""

    types: tuple[type, ...]
    uav_id: str | None = None

    def check_sender(self, msg: Any) -> Any:
        """`msg` if it may travel on this key: a UAV key carries only that UAV's messages."""
        sender = getattr(msg, "uav_id", None)
        if self.uav_id is not None and sender != self.uav_id:
            raise WireError("uav_id", "is not the UAV its key names", sender)
        return msg


@dataclass(frozen=True)
class Keys:
    """The keys of one run (see the table in the module docstring)."""

    run: str

    def __post_init__(self) -> None:
        check_name("run", self.run)

    @property
    def root(self) -> str:
        return f"dcuav/{self.run}"

    @property
    def all(self) -> str:
        return f"{self.root}/**"

    @property
    def clock(self) -> str:
        return f"{self.root}/clock"

    @property
    def obstacles(self) -> str:
        return f"{self.root}/obstacles"

    @property
    def observed(self) -> str:
        return f"{self.root}/obstacles/observed"

    @property
    def envelopes(self) -> str:
        return f"{self.root}/obstacles/envelopes"

    @property
    def events(self) -> str:
        return f"{self.root}/events"

    @property
    def done(self) -> str:
        return f"{self.root}/done"

    @property
    def archive(self) -> str:
        """The GCU's queryable of the proposals it received (replies, never samples: no
        subscriber of the run's keys decodes anything from it)."""
        return f"{self.root}/archive/plans"

    def uav_state(self, uav_id: str) -> str:
        return f"{self.root}/uav/{check_name('uav_id', uav_id)}/state"

    def uav_plan(self, uav_id: str) -> str:
        return f"{self.root}/uav/{check_name('uav_id', uav_id)}/plan"

    def uav_verdict(self, uav_id: str) -> str:
        return f"{self.root}/uav/{check_name('uav_id', uav_id)}/verdict"

    @property
    def uav_states(self) -> str:
        return f"{self.root}/uav/*/state"

    @property
    def uav_plans(self) -> str:
        return f"{self.root}/uav/*/plan"

    @property
    def alive_gcu(self) -> str:
        return f"{self.root}/alive/gcu"

    def alive_uav(self, uav_id: str) -> str:
        return f"{self.root}/alive/uav/{check_name('uav_id', uav_id)}"

    @property
    def alive_uavs(self) -> str:
        return f"{self.root}/alive/uav/*"

    @property
    def alive_recorder(self) -> str:
        return f"{self.root}/alive/recorder"

    def uav_id_of(self, key: str) -> str:
        """The UAV id in ``dcuav/<run>/uav/<id>/...`` or ``.../alive/uav/<id>``."""
        parts = str(key).split("/")
        if len(parts) >= 4 and parts[:2] == ["dcuav", self.run]:
            if parts[2] == "uav":
                return check_name("uav_id", parts[3])
            if parts[2:4] == ["alive", "uav"] and len(parts) == 5:
                return check_name("uav_id", parts[4])
        raise WireError("key", f"not a UAV key of run {self.run!r}", str(key))

    def expected_for(self, key: str) -> KeySpec:
        """The message classes allowed on `key` (the table in the module docstring) and the UAV
        id it names; `WireError` for a key that carries no messages of this run."""
        key = str(key)
        spec = self._run_keys.get(key)
        if spec is not None:
            return spec
        parts = key.split("/")
        if (
            len(parts) == 5
            and parts[:3] == ["dcuav", self.run, "uav"]
            and parts[4] in _PER_UAV
            and NAME_RE.fullmatch(parts[3])
        ):
            return KeySpec(_PER_UAV[parts[4]], parts[3])
        raise WireError("key", f"not a message key of run {self.run!r}", key)

    @cached_property
    def _run_keys(self) -> dict[str, KeySpec]:
        """The run-wide keys and what each carries (built once per `Keys`)."""
        return {
            self.clock: KeySpec((Tick,)),
            self.obstacles: KeySpec((messages.ObstacleStates,)),
            self.observed: KeySpec((messages.Observations,)),
            self.envelopes: KeySpec((messages.Envelopes,)),
            self.events: KeySpec((RunEvent,)),
            self.done: KeySpec((RunDone,)),
        }


# ---------------------------------------------------------------------------------------------
# Messages of the runtime protocol itself (the domain messages are in dcuav.common.domain.messages).
def _need(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _check_step_round(cls: str, step: Any, round_: Any) -> None:
    for name, value in (("step", step), ("round", round_)):
        _need(
            type(value) is int and 0 <= value < 2**31,
            f"{cls}.{name}: must be an int in [0, 2**31), got {value!r}",
        )


@dataclass(frozen=True)
class Tick:
    """GCU -> every UAV, on ``clock``: simulated time is now ``sim_time_s = step x dt_s``.

    A UAV flies one step to reach it (none at step 0) and answers with its `UavState` on
    ``uav/<id>/state``. A repeated tick (the GCU resends when an answer is late) is answered
    with the same report again.
    """

    step: int
    sim_time_s: float = field(metadata=spec(ge=0.0, finite=True))

    def __post_init__(self) -> None:
        _check_step_round("Tick", self.step, 0)


@dataclass(frozen=True)
class Turn:
    """GCU -> one UAV, on ``uav/<id>/verdict``: its move in round `round` of tick `step`.

    Round 0: `verdict` is the monitoring verdict for this UAV, or None ("propose a plan if you
    need one"). Later rounds: the GCU's verdict on the UAV's last proposal. The UAV answers
    every turn with an `Answer` of the same step and round.
    """

    uav_id: str
    step: int
    round: int
    verdict: messages.Verdict | None

    def __post_init__(self) -> None:
        check_name("Turn.uav_id", self.uav_id)
        _check_step_round("Turn", self.step, self.round)
        if self.verdict is not None:
            _need(
                self.verdict.uav_id == self.uav_id,
                f"Turn.verdict.uav_id: {self.verdict.uav_id!r} is not {self.uav_id!r}",
            )


@dataclass(frozen=True)
class Answer:
    """UAV -> GCU, on ``uav/<id>/plan``: its answer to the turn (`step`, `round`): a new
    `PlanProposal`, or None (nothing to propose: approval stored, continue, or no plan needed).
    """

    uav_id: str
    step: int
    round: int
    proposal: messages.PlanProposal | None

    def __post_init__(self) -> None:
        check_name("Answer.uav_id", self.uav_id)
        _check_step_round("Answer", self.step, self.round)
        if self.proposal is not None:
            _need(
                self.proposal.uav_id == self.uav_id,
                f"Answer.proposal.uav_id: {self.proposal.uav_id!r} is not {self.uav_id!r}",
            )


@dataclass(frozen=True)
class RunEvent:
    """Anyone -> all, on ``events``: one line of the run's event log (GCU verdicts, a UAV
    holding, ...). `source` is ``gcu`` or a UAV id."""

    sim_time_s: float = field(metadata=spec(ge=0.0))
    source: str
    kind: str
    text: str


@dataclass(frozen=True)
class RunDone:
    """GCU -> all, on ``done``: the run ended (`reason`); `summary_json` is the summary of
    issue 3's contract (``summary.json``) as JSON text; `proposals`: how many distinct plan
    proposals (`Answer`s with one) the GCU received, all of them on its ``archive`` queryable
    until it leaves (a logger that recorded fewer asks it for the rest)."""

    sim_time_s: float = field(metadata=spec(ge=0.0))
    reason: str
    ok: bool
    summary_json: str = field(metadata=spec(max_len=MAX_PAYLOAD_BYTES))
    proposals: int = field(default=0, metadata=spec(ge=0))


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


# ---------------------------------------------------------------------------------------------
# Arrays
def _pack_array(arr: np.ndarray) -> msgpack.ExtType:
    arr = np.asarray(arr)
    dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder not in ("|", "<") else arr.dtype
    arr = np.ascontiguousarray(arr, dtype=dt)
    if arr.dtype.str not in ALLOWED_DTYPES:
        raise WireError("array", f"dtype {arr.dtype.str} is not allowed", arr)
    if arr.ndim > MAX_NDIM:
        raise WireError("array", f"ndim {arr.ndim} > {MAX_NDIM}", arr)
    header = msgpack.packb([arr.dtype.str, list(arr.shape)])
    return msgpack.ExtType(ARRAY_EXT, header + arr.tobytes())


class _RawArray:
    """An array as it came off the wire, not yet checked against its field's hint."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        self.array = array


_MAX_HEADER_BYTES = 64  # [dtype, shape] takes at most 1 + 4 + 1 + MAX_NDIM x 9 = 42 bytes


def _unpack_array(data: bytes) -> _RawArray:
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=_MAX_HEADER_BYTES)
    unpacker.feed(data[:_MAX_HEADER_BYTES])  # a header beyond it is unreadable: no more work
    try:
        header = unpacker.unpack()
    except (ValueError, TypeError, msgpack.UnpackException, msgpack.OutOfData) as exc:
        raise WireError("array", f"unreadable header ({exc})") from None
    offset = unpacker.tell()
    if not (isinstance(header, list) and len(header) == 2):
        raise WireError("array", "header must be [dtype, shape]", header)
    dtype, shape = header
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise WireError("array.dtype", f"not one of {sorted(ALLOWED_DTYPES)}", dtype)
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise WireError("array.shape", f"must be a list of at most {MAX_NDIM} ints", shape)
    if not all(type(n) is int and 0 <= n < 2**31 for n in shape):
        raise WireError("array.shape", "dimensions must be ints in [0, 2**31)", shape)
    raw = memoryview(data)[offset:]  # no copy: `frombuffer(...).copy()` below owns the array
    itemsize = np.dtype(dtype).itemsize
    if math.prod(shape) * itemsize != len(raw):
        raise WireError(
            "array",
            f"shape {shape} x itemsize {itemsize} != {len(raw)} bytes of data",
        )
    return _RawArray(np.frombuffer(raw, dtype=dtype).reshape(shape).copy())


def _ext_hook(code: int, data: bytes) -> Any:
    if code != ARRAY_EXT:
        raise WireError("ext", f"unknown msgpack ext type {code}")
    return _unpack_array(data)


# ---------------------------------------------------------------------------------------------
# The bounds of decoding (module docstring, "Bounds"): the payload's structure is walked before
# msgpack builds anything. What each first byte of a msgpack value is (the msgpack spec's
# format table): (kind, size, n): `size` bytes (big-endian) follow with the length or count,
# else it is `n`. _SKIP: a scalar or string of that many more bytes; _EXT: that many data
# bytes after a type byte; _ARRAY / _MAP: that many items / pairs; _BAD: 0xc1 (never used).
_SKIP, _EXT, _ARRAY, _MAP, _BAD = range(5)


def _formats() -> tuple[tuple[int, int, int], ...]:
    table = [(_SKIP, 0, 0)] * 256  # fixints, nil, false, true
    for b in range(0x80, 0x90):
        table[b] = (_MAP, 0, b & 0x0F)
    for b in range(0x90, 0xA0):
        table[b] = (_ARRAY, 0, b & 0x0F)
    for b in range(0xA0, 0xC0):
        table[b] = (_SKIP, 0, b & 0x1F)  # fixstr
    table[0xC1] = (_BAD, 0, 0)
    for b, size in ((0xC4, 1), (0xC5, 2), (0xC6, 4), (0xD9, 1), (0xDA, 2), (0xDB, 4)):
        table[b] = (_SKIP, size, 0)  # bin 8/16/32, str 8/16/32
    for b, size in ((0xC7, 1), (0xC8, 2), (0xC9, 4)):
        table[b] = (_EXT, size, 0)
    for b, n in ((0xCA, 4), (0xCB, 8), (0xCC, 1), (0xCD, 2), (0xCE, 4), (0xCF, 8)):
        table[b] = (_SKIP, 0, n)  # float 32/64, uint 8..64
    for b, n in ((0xD0, 1), (0xD1, 2), (0xD2, 4), (0xD3, 8)):
        table[b] = (_SKIP, 0, n)  # int 8..64
    for b, n in ((0xD4, 1), (0xD5, 2), (0xD6, 4), (0xD7, 8), (0xD8, 16)):
        table[b] = (_EXT, 0, n)  # fixext 1..16
    table[0xDC], table[0xDD] = (_ARRAY, 2, 0), (_ARRAY, 4, 0)
    table[0xDE], table[0xDF] = (_MAP, 2, 0), (_MAP, 4, 0)
    return tuple(table)


_FORMATS = _formats()


def _scan(data: bytes) -> None:
    """`WireError` unless the msgpack structure of `data` keeps within the bounds: at most
    `MAX_ITEMS` values (declared lengths count when declared), `MAX_DEPTH` levels of nesting
    and `MAX_ARRAYS` ext values, all of type `ARRAY_EXT`; builds nothing, reads each value
    header once and skips string and ext bytes by their length, so it stops after at most
    MAX_ITEMS steps. Values cut short are rejected here too; what is left (bytes after the
    message, a string that is not UTF-8, map keys) msgpack checks."""
    end, pos, budget, arrays = len(data), 0, MAX_ITEMS, 0
    formats = _FORMATS
    stack = []  # values still to read in each enclosing container
    left = 1  # ... and in the innermost one (at first the payload itself: one value)
    while True:
        while left:
            left -= 1
            if pos >= end:
                raise WireError("payload", f"not msgpack (cut short at byte {end})")
            kind, size, n = formats[data[pos]]
            if size:
                n = int.from_bytes(data[pos + 1 : pos + 1 + size], "big")
            pos += 1 + size
            if kind == _SKIP:
                pos += n
            elif kind == _EXT:
                code = data[pos] - 256 * (data[pos] > 127) if pos < end else ARRAY_EXT
                if code != ARRAY_EXT:
                    raise WireError("ext", f"unknown msgpack ext type {code}")
                arrays += 1
                if arrays > MAX_ARRAYS:
                    raise WireError("payload", f"more than {MAX_ARRAYS} arrays")
                pos += 1 + n
            elif kind != _BAD:  # an array or a map, at depth len(stack) + 1
                if len(stack) >= MAX_DEPTH:
                    raise WireError("payload", f"nested too deeply (more than {MAX_DEPTH} levels)")
                n = 2 * n if kind == _MAP else n
                budget -= n
                if budget < 0:
                    raise WireError("payload", f"more than {MAX_ITEMS} values")
                stack.append(left)
                left = n
            else:
                raise WireError("payload", f"not msgpack (byte 0xc1 at {pos - 1})")
        if not stack:
            break
        left = stack.pop()
    if pos > end:
        raise WireError("payload", f"not msgpack (cut short at byte {end})")


# ---------------------------------------------------------------------------------------------
# The codec: a registry of message classes by name, type-directed encoding and decoding.
# How a class is decoded: its field names, those that may be left out (`spec(omissible=True)`),
# and per field (name, convert(value, path), init).
_Plan = tuple[frozenset[str], frozenset[str], tuple[tuple[str, Any, bool], ...]]


def _omissible(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("wire", {}).get("omissible"))


class Codec:
    """Encodes and decodes the message dataclasses given to it (names must be unique).

    The registry is fixed at construction (read-only afterwards): a codec of other classes is
    a new `Codec`, never a change to the shared `CODEC`.
    """

    def __init__(self, *classes: type) -> None:
        found: dict[str, type] = {}
        for cls in classes:
            if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
                raise TypeError(f"{cls!r} is not a dataclass type")
            known = found.get(cls.__name__)
            if known is not None and known is not cls:
                raise TypeError(f"two message classes named {cls.__name__}: {known!r}, {cls!r}")
            found[cls.__name__] = cls
        self._types: Mapping[str, type] = types.MappingProxyType(found)
        # How to decode each class, built now (its annotations resolved: a bad one fails at
        # construction; a converter never raises while it is built: an unsupported hint
        # fails when a value reaches it), read-only afterwards.
        self._plans: Mapping[type, _Plan] = types.MappingProxyType(
            {cls: self._build_plan(cls) for cls in found.values()}
        )

    @property
    def types(self) -> dict[str, type]:
        """Every registered class by name."""
        return dict(self._types)

    # -- encoding ------------------------------------------------------------------------------
    def encode(self, msg: Any) -> bytes:
        """The msgpack payload of a registered message."""
        name = type(msg).__name__
        body = self._encode_body(msg, name)
        try:
            payload = msgpack.packb({"v": SCHEMA_VERSION, **body}, use_bin_type=True)
        except (OverflowError, TypeError, ValueError) as exc:
            raise WireError(name, f"cannot pack ({type(exc).__name__}: {exc})") from None
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise WireError(name, f"payload of {len(payload)} bytes is too large")
        return payload

    def _encode_body(self, msg: Any, path: str) -> dict[str, Any]:
        cls = type(msg)
        if self._types.get(cls.__name__) is not cls:
            raise WireError(path, f"{cls.__name__} is not a registered message type")
        hints = _hints(cls)
        body = {
            f.name: self._to_wire(value, hints[f.name], f"{path}.{f.name}")
            for f in dataclasses.fields(cls)
            if (value := getattr(msg, f.name)) is not None or not _omissible(f)
        }
        return {"type": cls.__name__, "body": body}

    def _to_wire(self, value: Any, hint: Any, path: str) -> Any:
        origin = typing.get_origin(hint)
        if origin in (typing.Union, types.UnionType):
            if value is None:
                return None
            for arg in typing.get_args(hint):
                if arg is not type(None) and _matches(value, arg):
                    return self._to_wire(value, arg, path)
            raise WireError(path, f"value does not match {hint}", value)
        if origin in (tuple, list):
            args = typing.get_args(hint)
            if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
                if len(value) != len(args):
                    raise WireError(path, f"must have {len(args)} items", value)
                return [
                    self._to_wire(v, a, f"{path}[{i}]")
                    for i, (v, a) in enumerate(zip(value, args, strict=True))
                ]
            item = args[0] if args else Any
            return [self._to_wire(v, item, f"{path}[{i}]") for i, v in enumerate(value)]
        if origin in (dict, Mapping):
            args = typing.get_args(hint)
            item = args[1] if args else Any
            return {str(k): self._to_wire(v, item, f"{path}[{k!r}]") for k, v in value.items()}
        if isinstance(hint, type):
            if dataclasses.is_dataclass(hint):
                return self._encode_body(value, path)
            if hint is np.ndarray:
                return _pack_array(value)
            if hint in (float, int, bool) and not isinstance(value, np.ndarray):
                return hint(value)
        return self._untyped_to_wire(value, path)

    def _untyped_to_wire(self, value: Any, path: str) -> Any:
        if value is None or isinstance(value, (bool, str, bytes)):
            return value
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)):
            return float(value)
        if isinstance(value, np.ndarray):
            return _pack_array(value)
        if isinstance(value, enum.Enum):
            return self._untyped_to_wire(value.value, path)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return self._encode_body(value, path)
        if isinstance(value, (list, tuple)):
            return [self._untyped_to_wire(v, f"{path}[{i}]") for i, v in enumerate(value)]
        if isinstance(value, Mapping):
            return {str(k): self._untyped_to_wire(v, f"{path}[{k!r}]") for k, v in value.items()}
        raise WireError(path, f"cannot encode a {type(value).__name__}", value)

    # -- decoding ------------------------------------------------------------------------------
    def decode(
        self, payload: bytes | bytearray, expected: type | tuple[type, ...] | None = None
    ) -> Any:
        """The message in `payload`, every field validated; raises `WireError` otherwise.

        expected: the message class(es) allowed on this key (anything else is rejected).
        """
        if not isinstance(payload, (bytes, bytearray)):
            raise WireError("payload", "must be bytes", type(payload).__name__)
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise WireError("payload", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
        payload = bytes(payload)
        _scan(payload)  # the bounds (module docstring), before anything is built
        try:
            obj = msgpack.unpackb(
                payload,
                raw=False,
                strict_map_key=True,
                ext_hook=_ext_hook,
                max_array_len=MAX_ITEMS,  # already checked by `_scan`: a second line
                max_map_len=MAX_ITEMS // 2,
                max_ext_len=MAX_PAYLOAD_BYTES,
            )
        except WireError:
            raise
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise WireError("payload", f"not msgpack ({type(exc).__name__}: {exc})") from None
        try:
            msg = self._decode_envelope(obj)
        except RecursionError:  # a value nested deeper than the stack (any field, ~1 KB)
            raise WireError("payload", "nested too deeply") from None
        if expected is not None and not isinstance(msg, expected):
            wanted = expected if isinstance(expected, tuple) else (expected,)
            names = " or ".join(c.__name__ for c in wanted)
            raise WireError("type", f"expected {names} on this key", type(msg).__name__)
        return msg

    def _decode_envelope(self, obj: Any) -> Any:
        if not isinstance(obj, dict):
            raise WireError("payload", "must be a map", obj)
        if obj.keys() != {"v", "type", "body"}:
            raise WireError("payload", "keys must be exactly v, type, body", sorted(map(str, obj)))
        version = obj["v"]
        if type(version) is not int or version != SCHEMA_VERSION:
            raise WireError(
                "v", f"unsupported schema version (this end speaks {SCHEMA_VERSION})", version
            )
        return self._decode_typed(obj["type"], obj["body"], None, "")

    def _decode_body(self, obj: Any, cls: type | None, path: str) -> Any:
        """A nested message: a map of its type and body."""
        if not isinstance(obj, dict) or obj.keys() != {"type", "body"}:
            raise WireError(path or "message", "must be a map with type and body", obj)
        return self._decode_typed(obj["type"], obj["body"], cls, path)

    def _decode_typed(self, name: Any, body: Any, cls: type | None, path: str) -> Any:
        """The message of type `name` (`cls` if given) whose fields are `body`."""
        if not isinstance(name, str) or name not in self._types:
            raise WireError(f"{path}.type" if path else "type", "unknown message type", name)
        found = self._types[name]
        if cls is not None and found is not cls:
            raise WireError(path, f"expected a {cls.__name__}", name)
        path = path or name
        if not isinstance(body, dict):
            raise WireError(f"{path}.body", "must be a map", body)
        names, omissible, plan = self._plans[found]  # every registered class has one
        if body.keys() != names:
            unknown = set(body) - names
            if unknown:
                shown = _short_repr(sorted(map(str, unknown)), _MAX_FIELD_CHARS)
                raise WireError(path, f"unknown fields {shown}")
            missing = names - set(body) - omissible
            if missing:
                raise WireError(path, f"missing fields {sorted(missing)}")
        kwargs = {}
        for fname, convert, init in plan:
            # every field is checked; an omissible one left out is None (its default)
            value = convert(body.get(fname), f"{path}.{fname}")
            if init:
                kwargs[fname] = value
        try:
            msg = found(**kwargs)
        except WireError:
            raise
        except (ValueError, TypeError) as exc:
            raise WireError(path, f"rejected by {name}: {exc}") from None
        return msg

    def _build_plan(self, cls: type) -> _Plan:
        """How to decode the fields of `cls`: their names, the omissible ones, and per field a
        converter ``convert(value, path)`` built from its type hint and wire metadata."""
        hints = _hints(cls)
        fields = dataclasses.fields(cls)
        for f in fields:
            nullable = type(None) in typing.get_args(hints[f.name])
            if _omissible(f) and not (nullable and f.default is None):
                raise TypeError(f"{cls.__name__}.{f.name}: an omissible field must default to None")
        convert = [self._converter(hints[f.name], f.metadata.get("wire", {})) for f in fields]
        return (
            frozenset(f.name for f in fields),
            frozenset(f.name for f in fields if _omissible(f)),
            tuple((f.name, c, f.init) for f, c in zip(fields, convert, strict=True)),
        )

    def _converter(self, hint: Any, meta: Mapping[str, Any]):
        """``convert(value, path)`` for values of type `hint`: the checked value, or
        `WireError` naming `path` (the rules of the module docstring, one per kind of hint)."""
        origin = typing.get_origin(hint)
        if hint is Any:
            return lambda value, path: _untyped(value)
        if origin in (typing.Union, types.UnionType):
            args = typing.get_args(hint)
            nullable = type(None) in args
            members = [self._converter(a, meta) for a in args if a is not type(None)]

            def union(value, path):
                if value is None:
                    if nullable:
                        return None
                    raise WireError(path, "must not be null")
                problems = []
                for convert in members:
                    try:
                        return convert(value, path)
                    except WireError as exc:
                        problems.append(exc.problem)
                raise WireError(path, f"matches none of {hint} ({'; '.join(problems)})", value)

            return union
        if origin is Literal:
            allowed = typing.get_args(hint)

            def literal(value, path):
                if not any(type(value) is type(a) and value == a for a in allowed):
                    raise WireError(path, f"must be one of {list(allowed)}", value)
                return value

            return literal
        if origin in (tuple, list):
            args = typing.get_args(hint)
            if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
                items = [self._converter(a, {}) for a in args]

                def fixed(value, path):
                    if not isinstance(value, list):
                        raise WireError(path, "must be a list", value)
                    if len(value) != len(items):
                        raise WireError(path, f"must have {len(items)} items, has {len(value)}")
                    return tuple(
                        convert(v, f"{path}[{i}]")
                        for i, (v, convert) in enumerate(zip(value, items, strict=True))
                    )

                return fixed
            item = self._converter(args[0] if args else Any, meta)
            as_tuple = origin is tuple

            def sequence(value, path):
                if not isinstance(value, list):
                    raise WireError(path, "must be a list", value)
                out = [item(v, f"{path}[{i}]") for i, v in enumerate(value)]
                return tuple(out) if as_tuple else out

            return sequence
        if origin in (dict, Mapping):
            args = typing.get_args(hint)
            key_hint, item_hint = (args[0], args[1]) if args else (str, Any)
            item = self._converter(item_hint, meta)

            def mapping(value, path):
                if not isinstance(value, dict):
                    raise WireError(path, "must be a map", value)
                out = {}
                for k, v in value.items():
                    if key_hint is str and not isinstance(k, str):
                        raise WireError(path, "keys must be strings", k)
                    out[k] = item(v, f"{path}[{_short_repr(k, 40)}]")  # a key may be long
                return out

            return mapping
        if isinstance(hint, type):
            if dataclasses.is_dataclass(hint):
                return lambda value, path: self._decode_body(value, hint, path)
            if issubclass(hint, enum.Enum):

                def member(value, path):
                    try:
                        return hint(value)
                    except (ValueError, TypeError):
                        raise WireError(path, f"not a {hint.__name__}", value) from None

                return member
            return lambda value, path: _scalar(value, hint, path, meta)

        def unsupported(value, path):
            raise WireError(path, f"unsupported field type {hint}")

        return unsupported


def _matches(value: Any, hint: Any) -> bool:
    """Whether `value` can be encoded as `hint` (to pick a member of a union)."""
    origin = typing.get_origin(hint) or hint
    if origin is Literal:
        return value in typing.get_args(hint)
    if not isinstance(origin, type):
        return True
    if origin is float:
        return isinstance(value, (float, int, np.floating, np.integer)) and not isinstance(
            value, bool
        )
    if origin is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if origin in (tuple, list):
        return isinstance(value, (tuple, list))
    if origin is dict:
        return isinstance(value, Mapping)
    return isinstance(value, origin)


def _untyped(value: Any) -> Any:
    if isinstance(value, _RawArray):
        return value.array
    if isinstance(value, list):
        return [_untyped(v) for v in value]
    if isinstance(value, dict):
        return {k: _untyped(v) for k, v in value.items()}
    return value


def _scalar(value: Any, hint: type, path: str, meta: Mapping[str, Any]) -> Any:
    if hint is np.ndarray:
        return _array(value, path, meta)
    if hint is bool:
        if type(value) is not bool:
            raise WireError(path, "must be a bool", value)
        return value
    if hint is int:
        if type(value) is not int:
            raise WireError(path, "must be an int", value)
        return _bounded(value, path, meta)
    if hint is float:
        if type(value) not in (int, float):
            raise WireError(path, "must be a number", value)
        return _bounded(float(value), path, meta)
    if hint is str:
        if type(value) is not str:
            raise WireError(path, "must be a string", value)
        if len(value) > meta.get("max_len", MAX_STR_LEN):
            raise WireError(path, f"longer than {meta.get('max_len', MAX_STR_LEN)} characters")
        return value
    if hint is type(None):
        if value is not None:
            raise WireError(path, "must be null", value)
        return None
    raise WireError(path, f"unsupported field type {hint.__name__}")


def _bounded(value: float, path: str, meta: Mapping[str, Any]) -> Any:
    if isinstance(value, float) and math.isnan(value):
        raise WireError(path, "must not be NaN", value)
    if meta.get("finite") and not math.isfinite(value):
        raise WireError(path, "must be finite", value)
    if "ge" in meta and not value >= meta["ge"]:
        raise WireError(path, f"must be >= {meta['ge']}", value)
    if "le" in meta and not value <= meta["le"]:
        raise WireError(path, f"must be <= {meta['le']}", value)
    return value


def _array(value: Any, path: str, meta: Mapping[str, Any]) -> np.ndarray:
    if not isinstance(value, _RawArray):
        raise WireError(path, "must be an array", value)
    arr = value.array
    want_dtype = meta.get("dtype")
    if want_dtype is not None:
        if arr.dtype != np.dtype(want_dtype):
            raise WireError(path, f"must have dtype {want_dtype}", arr)
    elif arr.dtype.kind != "f":
        raise WireError(path, "must be a float array", arr)
    elif arr.dtype != np.float64:
        arr = value.array = arr.astype(np.float64)  # frees the raw one: one copy at a time
    shape = meta.get("shape")
    if shape is not None:
        ok = len(shape) == arr.ndim and all(
            want is None or want == got for want, got in zip(shape, arr.shape, strict=True)
        )
        if not ok:
            shown = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise WireError(path, f"must have shape {shown}", arr)
    return arr


# ---------------------------------------------------------------------------------------------
# The codec of the runtime: the protocol messages above and every message of
# dcuav.common.domain.messages.
_PER_UAV = {"state": (messages.UavState,), "verdict": (Turn,), "plan": (Answer,)}  # Keys
CODEC = Codec(Tick, Turn, Answer, RunEvent, RunDone, *messages.MESSAGE_TYPES)


def encode(msg: Any) -> bytes:
    """`CODEC.encode`: the payload of any runtime message."""
    return CODEC.encode(msg)


def decode(payload: bytes | bytearray, expected: type | tuple[type, ...] | None = None) -> Any:
    """`CODEC.decode`: the validated message in `payload`, or `WireError`."""
    return CODEC.decode(payload, expected)


def message_types() -> dict[str, type]:
    """Every message class of the runtime by name."""
    return CODEC.types


def round_trip(msg: Any, codec: Codec = CODEC) -> Any:
    """decode(encode(msg)): what a receiver gets."""
    return codec.decode(codec.encode(msg))


def fields_equal(a: Any, b: Any) -> bool:
    """Deep equality of two messages, arrays compared bitwise (so NaN equals NaN)."""
    if type(a) is not type(b):
        return False
    if dataclasses.is_dataclass(a):
        return all(
            fields_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(fields_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(fields_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b
