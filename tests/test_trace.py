"""The trace schema shared by simulation, deployment and fitting (segment._trace)."""

import re

import numpy as np
import pytest

import segment
from segment import TraceError


def write_csv(path, text):
    path.write_text(text)
    return path


def simple_trace(n=50, dt=1e-3):
    t = np.arange(n) * dt
    return segment.make_trace(t, np.where(t > 0.01, 30.0, 0.0), 0.1 * (t > 0.02), 7)


def test_trace_csv_and_npz_round_trip(tmp_path):
    trace = simple_trace()
    for name in ("a.csv", "a.npz"):
        back = segment.read_trace(segment.write_trace(tmp_path / name, trace))
        for a, b in zip(trace, back, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-8)
    assert not list(tmp_path.glob("*.part"))


def test_trace_minimal_csv_columns_fit_as_they_are(tmp_path):
    lines = ["t,u,x,segment"] + [f"{k * 1e-3},{30.0 if k > 10 else 0.0},{0.01 * (k > 20)},3" for k in range(40)]
    trace = segment.read_trace(write_csv(tmp_path / "m.csv", "\n".join(lines)))
    (s,) = segment.split_series(trace)
    assert s.segment == 3 and s.experiment == 0 and s.dt == pytest.approx(1e-3)


def test_trace_duty_column_is_shifted_and_degrees_option_converts(tmp_path):
    lines = ["segment,t,duty,x"] + [f"1,{k * 1e-3},80,{10.0}" for k in range(30)]
    trace = segment.read_trace(write_csv(tmp_path / "d.csv", "\n".join(lines)), angle_unit="deg")
    assert np.all(trace.u == 30.0) and np.allclose(trace.x, np.deg2rad(10.0))


@pytest.mark.parametrize("text, message", [
    ("t,x,segment\n0,0,1\n", "missing column"),
    ("t,u,segment\n0,0,1\n", "missing column(s) x"),
    ("t,u,x,segment\n0,0,nan,1\n", "not finite"),
    ("t,u,x,segment\n0,0,,1\n", "empty value in column 'x'"),
    ("t,u,x,segment\n0,0,abc,1\n", "not a number"),
    ("", "the file is empty"),
    ("t,u,x,segment\n", "no samples"),
    ("t,u,x,segment\n0,0,45,1\n", "look like degrees"),
    ("t,u,x,segment\n0,20,0,1\n0.001,80,0,1\n", "looks like duty in %"),
    ("t,u,x,segment\n0,0,0,1.5\n", "integer ids"),
])
def test_trace_bad_files_get_clear_errors(tmp_path, text, message):
    with pytest.raises(TraceError, match=message.replace("(", r"\(").replace(")", r"\)")):
        segment.read_trace(write_csv(tmp_path / "bad.csv", text))


def test_trace_series_checks_time_and_length():
    t = np.arange(40) * 1e-3
    with pytest.raises(TraceError, match="not strictly increasing"):
        segment.split_series(segment.make_trace(np.r_[t[:20], t[19], t[21:]], 0.0, 0.0, 1))
    with pytest.raises(TraceError, match="irregular sampling"):
        segment.split_series(segment.make_trace(np.r_[t[:20], t[20:] + 5e-4], 0.0, 0.0, 1))
    few = segment.make_trace(np.r_[t, t[:3]], 0.0, 0.0, np.r_[np.ones(40), 2 * np.ones(3)])
    with pytest.raises(TraceError, match="segment 2, experiment 0 has 3 samples"):
        segment.split_series(few)


def test_trace_unknown_format_and_missing_file(tmp_path):
    with pytest.raises(TraceError, match="unknown trace format"):
        segment.read_trace(write_csv(tmp_path / "a.txt", "t,u,x,segment\n"))
    with pytest.raises(TraceError, match="no such file"):
        segment.read_trace(tmp_path / "none.csv")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(TraceError, match="not a readable NPZ"):
        segment.read_trace(tmp_path / "broken.npz")


def test_trace_damaged_and_odd_files_get_clear_errors(tmp_path):
    t = np.arange(30) * 1e-3
    good = {"t": t, "u": np.full(30, 30.0), "x": np.zeros(30), "segment": np.ones(30)}
    np.savez(tmp_path / "ok.npz", **good)
    cases = []
    data = (tmp_path / "ok.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    cases.append(("truncated.npz", "not a zip archive"))
    np.save(tmp_path / "array.npy", t)
    (tmp_path / "array.npz").write_bytes((tmp_path / "array.npy").read_bytes())
    cases.append(("array.npz", "a .npy array renamed .npz"))
    np.savez(tmp_path / "complex.npz", **{**good, "x": good["x"] + 1j})
    cases.append(("complex.npz", "column 'x' is complex"))
    structured = np.zeros(30, dtype=[("a", float), ("b", float)])
    np.savez(tmp_path / "structured.npz", **{**good, "u": structured})
    cases.append(("structured.npz", "column 'u' is a"))
    (tmp_path / "latin1.csv").write_bytes(b"t,u,x,segment\n0,0,0,1\n0.001,0,0,1 \xe9\n")
    cases.append(("latin1.csv", "line 3: not UTF-8 text"))
    (tmp_path / "twice.csv").write_text("t,u,x,x,segment\n0,0,0,0,1\n")
    cases.append(("twice.csv", "column(s) 'x' appear more than once"))
    for name, message in cases:
        with pytest.raises(TraceError, match=re.escape(message)):
            segment.read_trace(tmp_path / name)
        assert str(tmp_path / name) in str(pytest.raises(TraceError, segment.read_trace, tmp_path / name).value)


def test_trace_csv_with_a_utf8_byte_order_mark_is_read(tmp_path):
    lines = ["t,u,x,segment"] + [f"{k * 1e-3},{30.0 if k > 10 else 0.0},0.0,3" for k in range(40)]
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + "\n".join(lines).encode())
    (s,) = segment.split_series(segment.read_trace(tmp_path / "bom.csv"))
    assert s.segment == 3 and s.t.size == 40


def rows_text(n, segment_id=2):
    return "".join(f"{k * 1e-3:.6f},{10.0 if k > 10 else 0.0},{0.001 * k},{segment_id},0\n" for k in range(n))


def test_a_last_row_cut_short_by_a_killed_writer_is_left_out_with_a_warning(tmp_path):
    whole = "t,u,x,segment,experiment\n" + rows_text(40)
    path = write_csv(tmp_path / "killed.csv", whole + "0.040000,10.0,0.0")  # the write stopped mid-row
    with pytest.warns(segment.TraceWarning, match=r"line 42: the last row is cut short \(3 of 5 columns"):
        trace = segment.read_trace(path)
    assert trace.t.size == 40 and trace.x[-1] == pytest.approx(0.039)
    # The same row with its line break is a damaged file, not a torn write: an error naming it.
    with pytest.raises(TraceError, match="line 42: empty value in column 'segment'"):
        segment.read_trace(write_csv(tmp_path / "short.csv", whole + "0.040000,10.0,0.0\n"))
    # So is a short row before the last, and a whole last row without a line break is a sample.
    with pytest.raises(TraceError, match="line 2: empty value"):
        segment.read_trace(write_csv(tmp_path / "middle.csv", "t,u,x,segment,experiment\n0,0,0\n" + rows_text(40)))
    assert segment.read_trace(write_csv(tmp_path / "whole.csv", whole.rstrip("\n"))).t.size == 40


def test_trim_torn_tail_cuts_back_to_the_last_line_break(tmp_path):
    whole = "t,u,x,segment,experiment\n" + rows_text(5000)  # longer than one read-back block
    path = write_csv(tmp_path / "a.csv", whole + "0.040000,10.0,0.0")
    assert segment.trim_torn_tail(path) == len("0.040000,10.0,0.0")
    assert path.read_text() == whole
    assert segment.trim_torn_tail(path) == 0 and path.read_text() == whole
    path.write_text("")
    assert segment.trim_torn_tail(path) == 0
    path.write_text("x" * 100_000)  # no line break at all: nothing of it is whole
    assert segment.trim_torn_tail(path) == 100_000 and path.read_bytes() == b""


def test_an_interrupted_write_leaves_the_previous_file_and_no_part(tmp_path):
    from segment.internal import atomic_path

    path = segment.write_trace(tmp_path / "a.csv", segment.make_trace(np.arange(30) * 1e-3, 0.0, 0.0, 1))
    before = path.read_bytes()
    with pytest.raises(KeyboardInterrupt), atomic_path(path) as tmp:
        tmp.write_text("half a file")
        raise KeyboardInterrupt
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]
    with pytest.raises(TraceError, match="unknown trace format"):
        segment.write_trace(tmp_path / "a.txt", segment.make_trace(np.arange(30) * 1e-3, 0.0, 0.0, 1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]


def test_series_are_grouped_alike_whether_their_rows_are_runs_or_interleaved():
    """Rows of each (segment, experiment) in one run each (as recorders write them) and the
    same rows interleaved give the same series, pairs in order of first appearance, rows in order."""
    t = np.arange(300) * 1e-3
    parts = [segment.make_trace(t, 0.1 * k, np.sin(t + k), seg, exp) for k, (seg, exp) in
             enumerate([(3, 0), (1, 0), (3, 1), (1, 1)])]
    runs = segment.concat_traces(parts)
    order = np.argsort(np.tile(np.arange(300), 4), kind="stable")  # row i of every pair, then row i + 1, ...
    mixed = runs._replace(**{f: getattr(runs, f)[order] for f in ("t", "u", "x", "segment", "experiment")})
    for trace in (runs, mixed):
        series = segment.split_series(trace)
        assert [(s.segment, s.experiment) for s in series] == [(3, 0), (1, 0), (3, 1), (1, 1)]
        for k, s in enumerate(series):
            np.testing.assert_array_equal(s.t, t)
            np.testing.assert_array_equal(s.x, np.sin(t + k))
            assert np.all(s.u == np.float64(0.1 * k)) and s.dt == pytest.approx(1e-3)
    # a pair whose rows come back after another pair's is still one series (the sorted path)
    split = segment.concat_traces([parts[0], parts[1], segment.make_trace(t + 0.3, 0.0, 0.0, 3, 0)])
    assert [s.t.size for s in segment.split_series(split)] == [600, 300]
