"""fvla_rl/spans.py: the timing spans the training loop emits and the benchmarks read."""

import pytest

from fvla_rl.spans import SpanRecorder, span


def test_a_recorder_gets_every_span_that_ends_inside_it_in_the_order_they_end():
    with span("before"):
        pass
    with SpanRecorder() as rec:
        with span("outer") as outer:
            with span("inner"):
                pass
            outer.value = "kept by the emitter, not by the base recorder"
    with span("after"):
        pass
    assert [name for name, _, _ in rec.spans] == ["inner", "outer"]
    (_, s_in, e_in), (_, s_out, e_out) = rec.spans
    assert s_out <= s_in <= e_in <= e_out


def test_a_subclass_sees_the_value_and_nested_recorders_both_get_each_span():
    class Values(SpanRecorder):
        def add(self, s):
            super().add(s)
            self.last = s.value

    with SpanRecorder() as outer, Values() as inner:
        with span("sampling") as s:
            s.value = 7
    assert inner.last == 7 and [n for n, _, _ in outer.spans] == [n for n, _, _ in inner.spans] == ["sampling"]


def test_a_span_cut_short_by_an_exception_is_not_recorded_and_the_error_passes_through():
    with SpanRecorder() as rec, pytest.raises(KeyError):
        with span("fails"):
            raise KeyError("x")
    assert rec.spans == []


def test_spans_are_torch_profiler_ranges():
    from torch.profiler import profile

    with profile() as prof:
        with span("fvla_phase"):
            pass
    assert "fvla_phase" in {e.name for e in prof.events()}
