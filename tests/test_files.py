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
