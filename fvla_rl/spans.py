"""Named timing spans of the training loop's phases, for the benchmarks and profilers.

    with span("forward"):                   # the loop (fvla_rl.runs.train): one phase of a step
        out = loss(batch)

    with SpanRecorder() as rec:             # a benchmark (fvla_rl.benchmarks.pretrain): every span that ends inside,
        pretrain(cfg)                       # in the order they end
    rec.spans                               # [(name, start, end), ...] in time.perf_counter() seconds

Each span is also a ``torch.profiler.record_function`` range, so a torch profiler trace shows the same phases. The
loop says where its phases are, so a benchmark reads them instead of replacing the functions a stage calls (which
silently measures nothing once the stage imports those functions another way). Without an active recorder a span
costs a profiler range and a clock read, microseconds against a training step's milliseconds.

Spans of one process, recorded on the thread that runs the loop; CUDA work is not waited for (a span around a kernel
launch measures the launch), which is what the CPU benchmarks need. A leaf module: it imports nothing from fvla_rl,
so any package may emit spans (docs/architecture.md).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator

from torch.profiler import record_function

_RECORDERS: list[SpanRecorder] = []


class Span:
    """One timed phase: ``name``, ``start`` / ``end`` (``time.perf_counter()`` seconds) and ``value``, what the phase
    produced when the emitter hands it over (the loop: the batch it drew) for a recorder that wants to look at it."""

    __slots__ = ("name", "start", "end", "value")

    def __init__(self, name: str):
        self.name, self.start, self.end, self.value = name, 0.0, 0.0, None


class SpanRecorder:
    """Collects ``(name, start, end)`` of every span that ends while it is active (``with SpanRecorder() as rec``).

    Override :meth:`add` to look at the spans as they end (their ``value`` too); the base class keeps no value, so
    recording a long run does not hold on to its batches."""

    def __init__(self):
        self.spans: list[tuple[str, float, float]] = []

    def add(self, span: Span) -> None:
        self.spans.append((span.name, span.start, span.end))

    def __enter__(self) -> SpanRecorder:
        _RECORDERS.append(self)
        return self

    def __exit__(self, *exc) -> None:
        _RECORDERS.remove(self)


@contextmanager
def span(name: str) -> Iterator[Span]:
    """Time the block as the phase ``name``; every active :class:`SpanRecorder` gets it when the block ends without
    an exception (a phase cut short by one is not a phase)."""
    s = Span(name)
    with record_function(name):
        s.start = time.perf_counter()
        yield s
        s.end = time.perf_counter()
    for recorder in _RECORDERS:
        recorder.add(s)
