"""`pblrl export`: the metrics of every run at or below DIR as one tidy table (CSV or parquet),
written by `viz.export`."""

from __future__ import annotations


EXPORT_EPILOG = """\
examples:
  pblrl export runs/default --csv default.csv
  pblrl export runs/fig6a --parquet fig6a.parquet     # a sweep: the `run` column is N=25, ...
  pblrl export runs/default | head                      # CSV on stdout
In Python: pblrl_jax.viz.export.metrics_frame("runs/fig6a") returns the same table as a DataFrame.
"""


def register(sub, fmt) -> None:
    """`pblrl export`'s flags."""
    e = sub.add_parser("export", help="write runs' metrics as one table (CSV or parquet)",
                       description="Write the metrics of every run at or below DIR as one tidy "
                                   "table: a row per (run, seed, task), a column per metric "
                                   "(episode returns as name[0], name[1], ...). Needs pandas.",
                       epilog=EXPORT_EPILOG, formatter_class=fmt)
    e.add_argument("dir", metavar="DIR", help="run or group directory")
    dest = e.add_mutually_exclusive_group()
    dest.add_argument("--csv", metavar="FILE", help="CSV file ('-' or nothing: stdout)")
    dest.add_argument("--parquet", metavar="FILE", help="parquet file (needs pyarrow)")
    e.set_defaults(main=main)


def main(a) -> int:
    from pblrl_jax.runs import console
    from pblrl_jax.viz import export

    fmt, out = ("parquet", a.parquet) if a.parquet else ("csv", a.csv or "-")
    rows = export.write(a.dir, out, fmt)
    if out != "-":
        console.result(f"{rows} rows written to {out}")
    return 0
