"""Faults injected at the bus layer: loss, delay, jitter, duplication (so reordering) of the
messages a process publishes, for trying the runtime on a bad network (issue 14).

A `FaultSpec` is parsed from one line, as ``dcuav run ... --faults`` and the service commands'
``--faults`` (or ``DCUAV_FAULTS``) take it::

    drop=0.05,delay_ms=20,jitter_ms=10,dup=0.01,keys=uav/*/state|clock,seed=7

- ``drop``: probability that a message is not sent at all;
- ``dup``: probability that it is sent twice (the copy after the same delay, drawn again);
- ``delay_ms``: every message is held this long before it is sent; ``jitter_ms``: plus a
  uniform draw in [0, jitter_ms], so messages closer together than that can overtake each
  other (reordering);
- ``keys``: ``|``-separated patterns (`fnmatch`, ``*`` within a level) of the keys the faults
  apply to, relative to the run's root ``dcuav/<run>/`` (``clock``, ``uav/*/state``,
  ``uav/*/verdict``, ...); none: every key;
- ``seed``: the draws are a function of the seed, the process's role and the key, so a run
  can be repeated.

`FaultInjector` applies a spec to the puts of one process (`dcuav.common.net.bus`'s
`CountedPublisher`): a dropped message is counted and never reaches zenoh; a delayed one waits
in a heap served by one thread, in due-time order, and a message still waiting when the
process ends is dropped (counted). Liveliness tokens, queries and their replies are not
affected: what is tried is the data the runtime exchanges, not zenoh's own session protocol.
"""

from __future__ import annotations

import fnmatch
import heapq
import itertools
import logging
import random
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("dcuav.faults")

ENV_FAULTS = "DCUAV_FAULTS"
MAX_DELAY_MS = 60_000.0  # a message held longer than a minute is not a network, it is lost
MAX_PENDING = 100_000  # messages waiting at most (bounds memory); beyond: dropped, counted


class FaultError(ValueError):
    """A malformed fault spec: names the item and what is wrong with it."""


@dataclass(frozen=True)
class FaultSpec:
    drop: float = 0.0
    dup: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    keys: tuple[str, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "dup"):
            value = getattr(self, name)
            if not (isinstance(value, float | int) and 0.0 <= value <= 1.0):
                raise FaultError(f"faults: {name} must be a probability in [0, 1], got {value!r}")
        for name in ("delay_ms", "jitter_ms"):
            value = getattr(self, name)
            if not (isinstance(value, float | int) and 0.0 <= value <= MAX_DELAY_MS):
                raise FaultError(f"faults: {name} must be in [0, {MAX_DELAY_MS:g}], got {value!r}")
        for pattern in self.keys:
            if not pattern or pattern.startswith("/") or "**" in pattern:
                raise FaultError(f"faults: keys pattern {pattern!r} must be relative, without **")

    @property
    def active(self) -> bool:
        return bool(self.drop or self.dup or self.delay_ms or self.jitter_ms)

    @classmethod
    def parse(cls, text: str | None) -> FaultSpec | None:
        """The spec of one ``name=value,...`` line (module docstring); None for an empty one."""
        if text is None or not text.strip():
            return None
        values: dict = {}
        for item in text.split(","):
            name, sep, raw = item.strip().partition("=")
            if not sep or not raw.strip():
                raise FaultError(f"faults: {item.strip()!r} is not name=value")
            name, raw = name.strip(), raw.strip()
            if name in values:
                raise FaultError(f"faults: {name} given twice")
            try:
                if name in ("drop", "dup", "delay_ms", "jitter_ms"):
                    values[name] = float(raw)
                elif name == "seed":
                    values[name] = int(raw)
                elif name == "keys":
                    values[name] = tuple(p.strip() for p in raw.split("|"))
                else:
                    known = "drop, dup, delay_ms, jitter_ms, keys, seed"
                    raise FaultError(f"faults: unknown item {name!r} (known: {known})")
            except ValueError as exc:
                if isinstance(exc, FaultError):
                    raise
                raise FaultError(f"faults: {name}={raw!r} is not a number") from None
        return cls(**values)

    def __str__(self) -> str:
        parts = [f"{n}={getattr(self, n):g}" for n in ("drop", "dup", "delay_ms", "jitter_ms")
                 if getattr(self, n)]  # fmt: skip
        if self.keys:
            parts.append("keys=" + "|".join(self.keys))
        parts.append(f"seed={self.seed}")
        return ",".join(parts)


class FaultInjector:
    """Applies `spec` to the puts of one process (`role`: part of the draws' seed); `root`:
    the run's key root (``dcuav/<run>``) the spec's key patterns are relative to."""

    def __init__(self, spec: FaultSpec, *, role: str, root: str) -> None:
        self.spec = spec
        self.role = role
        self.root = root.rstrip("/") + "/"
        self.stats: Counter = Counter()
        self._rngs: dict[str, random.Random] = {}
        self._heap: list = []
        self._order = itertools.count()
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def applies(self, key: str) -> bool:
        if not self.spec.keys:
            return True
        rel = key[len(self.root) :] if key.startswith(self.root) else key
        return any(_match(rel, p) for p in self.spec.keys)

    def send(self, key: str, put: Callable[[bytes], None], payload: bytes) -> None:
        """Send `payload` with `put` (a publisher's), with the faults the spec draws for it."""
        spec = self.spec
        if not self.applies(key):
            put(payload)
            return
        rng = self._rng(key)
        if rng.random() < spec.drop:
            self.stats["dropped"] += 1
            return
        copies = 2 if rng.random() < spec.dup else 1
        self.stats["duplicated"] += copies - 1
        for _ in range(copies):
            wait_s = (spec.delay_ms + rng.uniform(0.0, spec.jitter_ms)) / 1000.0
            if wait_s <= 0:
                put(payload)
                continue
            self._later(time.monotonic() + wait_s, put, payload)
        self.stats["sent"] += 1

    def close(self) -> None:
        """Stop the delay thread; what still waits is dropped (counted as ``unsent``)."""
        with self._cond:
            self._closed = True
            self.stats["unsent"] += len(self._heap)
            self._heap.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)

    def _rng(self, key: str) -> random.Random:
        rng = self._rngs.get(key)
        if rng is None:
            seed = zlib.crc32(f"{self.spec.seed}/{self.role}/{key}".encode())
            rng = self._rngs[key] = random.Random(seed)
        return rng

    def _later(self, due: float, put: Callable[[bytes], None], payload: bytes) -> None:
        with self._cond:
            if self._closed or len(self._heap) >= MAX_PENDING:
                self.stats["unsent"] += 1
                return
            heapq.heappush(self._heap, (due, next(self._order), put, payload))
            self.stats["delayed"] += 1
            if self._thread is None:
                self._thread = threading.Thread(target=self._serve, name="faults", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _serve(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = None if not self._heap else self._heap[0][0] - time.monotonic()
                    self._cond.wait(timeout)
                if self._closed:
                    return
                _, _, put, payload = heapq.heappop(self._heap)
            try:
                put(payload)
            except Exception as exc:  # noqa: BLE001 - the publisher went away: count it
                self.stats["unsent"] += 1
                log.debug("a delayed message could not be sent: %r", exc)


def _match(rel: str, pattern: str) -> bool:
    """`fnmatch` level by level: ``*`` never crosses a ``/``."""
    a, b = rel.split("/"), pattern.split("/")
    return len(a) == len(b) and all(fnmatch.fnmatchcase(x, y) for x, y in zip(a, b, strict=True))
