"""poecal.files' Arrow columns to numpy without pandas: every type a result table holds, with nulls and several
chunks, read back as pyarrow's own Python values say, and pandas never imported on the way."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pyarrow as pa

from poecal import files


def test_arrow_columns_read_back_as_their_values_with_nulls_and_chunks():
    cols = {
        "ints": pa.chunked_array([pa.array([1, -2, 3], pa.int64()), pa.array([2**40], pa.int64())]),
        "int32": pa.chunked_array([pa.array([7, 8], pa.int32())]),
        "ints_null": pa.chunked_array([pa.array([1, None, 3], pa.int64())]),
        "floats": pa.chunked_array([pa.array([0.5, None]), pa.array([1e300, -0.0])]),
        "bools": pa.chunked_array([pa.array([True, False, True])]),
        "strings": pa.chunked_array([pa.array(["L_Hip<&>", None, "ü"])]),
    }
    for name, col in cols.items():
        got = files.numpy_values(col)
        want = col.to_pylist()
        assert len(got) == len(want), name
        for g, w in zip(got.tolist(), want):
            assert (w is None and (g is None or np.isnan(g))) or g == w, (name, g, w)
    sliced = pa.array(np.arange(10, dtype=np.int64)).slice(3, 4)  # an offset into the buffer
    assert files.numpy_values(sliced).tolist() == [3, 4, 5, 6]
    assert files.numpy_values(cols["ints"]).dtype == np.int64 and files.numpy_values(cols["bools"]).dtype == bool
    assert files.numpy_values(cols["ints_null"]).dtype == np.float64


def test_a_result_table_is_read_without_importing_pandas(tmp_path):
    files.write_table(tmp_path / "t.parquet", {"a": np.arange(3), "b": np.array(["x", "y", "z"]),
                                               "c": np.array([True, False, True]), "d": np.linspace(0, 1, 3)})
    code = ("import sys, pyarrow.parquet as pq; from poecal import files; "
            f"t = pq.ParquetFile({str(tmp_path / 't.parquet')!r}).read(); "
            "v = {c: files.numpy_values(t.column(c)).tolist() for c in t.column_names}; "
            "print(v, 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "{'a': [0, 1, 2], 'b': ['x', 'y', 'z'], 'c': [True, False, True], 'd': [0.0, 0.5, 1.0]} False"


def test_arrow_arrays_are_pyarrows_own_and_a_table_is_written_without_pandas_or_compute(tmp_path):
    """:func:`files.arrow_array` builds each column from its buffers: equal to pyarrow's own conversion (strings
    as Arrow's 32-bit-offset string, unicode and empty ones; None as the empty string, as the tables write it),
    and writing a table loads neither pandas nor pyarrow.compute (80 ms of a calibration's start)."""
    names = np.array(["L_Hip<&>", "", "ü", "a" * 300], dtype=object)
    got = files.arrow_array(names)
    assert got.type == pa.string() and got.equals(pa.array(list(names), pa.string()))
    assert files.arrow_array(np.array(["x", None], dtype=object)).to_pylist() == ["x", ""]
    for v, t in ((np.array([True, False, True]), pa.bool_()), (np.arange(5), pa.int64()),
                 (np.array([0.5, -0.0, np.nan]), pa.float64())):
        a = files.arrow_array(v)
        assert a.type == t and a.to_pylist()[:2] == pa.array(v[:2], t).to_pylist()
    code = ("import sys, numpy as np; from poecal import files; "
            f"files.write_table({str(tmp_path / 'w.parquet')!r}, {{'s': np.array(['x', 'yz']), 'f': np.ones(2)}}); "
            "print('pandas' in sys.modules, 'pyarrow.compute' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False False"


def test_integer_columns_of_every_width_read_as_pyarrow_says_without_compute():
    """Integers of each Arrow width and sign, sliced (an offset into the buffer) and chunked, as int64 values and as
    float64 (a nanosecond stamp rounded as float64 rounds it), and pyarrow.compute never loaded on the way."""
    code = r"""
import sys, numpy as np, pyarrow as pa
from poecal import files
def arr(values, t, valid=None):  # from buffers: pa.array on a list would itself load pandas and compute
    data = pa.py_buffer(np.array(values, dtype=str(t)))
    bits = None if valid is None else pa.py_buffer(np.packbits(np.array(valid, bool), bitorder="little"))
    return pa.Array.from_buffers(t, len(values), [bits, data], null_count=-1)
out = []
for t in (pa.int8(), pa.int16(), pa.int32(), pa.int64(), pa.uint8(), pa.uint16(), pa.uint32(), pa.uint64()):
    lo = -100 if pa.types.is_signed_integer(t) else 0
    col = pa.chunked_array([arr([lo, 1, 100, 7], t).slice(1), arr([5, lo], t)])
    out.append(files.numpy_values(col).tolist() == [1, 100, 7, 5, lo])
    out.append(files.numpy_column(col).tolist() == [1.0, 100.0, 7.0, 5.0, float(lo)])
stamp = 1_700_000_000_123_456_789
out.append(files.numpy_column(pa.chunked_array([arr([stamp], pa.int64())]))[0] == float(stamp))
nulls = files.numpy_column(pa.chunked_array([arr([3, 0], pa.int32(), [True, False])]))
out.append(nulls[0] == 3.0 and np.isnan(nulls[1]))
print(all(out), 'pyarrow.compute' in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True False"
