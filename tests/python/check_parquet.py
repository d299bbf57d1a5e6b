"""Read affmap Parquet outputs with pandas, polars and DuckDB and check they agree.

Usage: check_parquet.py EXPECT.json
EXPECT.json maps a Parquet path to {"rows": N, "columns": [...]}, optionally with
"schema_metadata": [keys] that pyarrow's read_table(...).schema.metadata must hold. Exits
non-zero, naming the file and the reader, on any disagreement.
"""
import json
import sys

import duckdb
import pandas as pd
import polars as pl
import pyarrow.parquet as pq


def main() -> int:
    expect = json.load(open(sys.argv[1]))
    for path, want in expect.items():
        pdf = pd.read_parquet(path)
        plf = pl.read_parquet(path)
        con = duckdb.connect()
        rows = con.execute(f"SELECT count(*) FROM read_parquet('{path}')").fetchone()[0]
        cols = [d[0] for d in con.execute(f"DESCRIBE SELECT * FROM read_parquet('{path}')").fetchall()]
        for reader, n, c in (("pandas", len(pdf), list(pdf.columns)), ("polars", plf.height, plf.columns), ("duckdb", rows, cols)):
            if n != want["rows"] or c != want["columns"]:
                print(f"{path}: {reader} reads {n} rows, columns {c}; expected {want}")
                return 1
        meta = pq.read_table(path).schema.metadata or {}
        for k in want.get("schema_metadata", []):
            if k.encode() not in meta:
                print(f"{path}: pyarrow's schema metadata has no {k!r} (keys: {sorted(meta)})")
                return 1
        # List columns (the features' sparse normals): the same number of elements and the
        # same sum of values in every reader.
        for c in cols:
            if not str(plf.schema[c]).startswith("List"):
                continue
            got = {
                "pandas": (int(pdf[c].map(len).sum()), int(pdf[c].map(lambda a: int(a.astype("int64").sum())).sum())),
                "polars": (int(plf[c].list.len().sum()), int(plf[c].explode().cast(pl.Int64).sum())),
                "duckdb": tuple(int(x or 0) for x in con.execute(
                    f'SELECT sum(len("{c}")), sum(list_sum("{c}")::BIGINT) FROM read_parquet(\'{path}\')').fetchone()),
            }
            if len(set(got.values())) != 1:
                print(f"{path}: readers disagree on list column {c}: {got}")
                return 1
            if want.get("list_elements", {}).get(c) not in (None, got["duckdb"][0]):
                print(f"{path}: list column {c} holds {got['duckdb'][0]} elements; expected {want['list_elements'][c]}")
                return 1
        # Values agree between readers (first numeric column).
        num = [c for c in pdf.columns if pdf[c].dtype.kind == "f"]
        if num and abs(float(pdf[num[0]].sum()) - float(plf[num[0]].sum())) > 1e-6 * max(1.0, abs(float(pdf[num[0]].sum()))):
            print(f"{path}: pandas and polars disagree on {num[0]}")
            return 1
    print(f"checked {len(expect)} files with pandas, polars and duckdb")
    return 0


if __name__ == "__main__":
    sys.exit(main())
