"""`pblrl plot`: learning curves (EMA-smoothed task return, a band over seeds) and the bounds at
each meta update of the runs at or below each DIR, drawn by `viz.plotting`."""

from __future__ import annotations

import sys

from pblrl_jax.commands import flags


PLOT_EPILOG = """\
examples:
  pblrl plot runs/default                            # runs/default/plots/returns.png (+ _bounds)
  pblrl plot runs/default --out default.png          # also writes default_bounds.png
  pblrl plot runs/fig2a --out fig2a.png --band 0.1std
  pblrl plot runs/a runs/b --out ab.png --ema 0.9 --title "s=0.1 vs s=0.5"
"""


def register(sub, fmt) -> None:
    """`pblrl plot`'s flags."""
    pl = sub.add_parser("plot", help="plot learning curves and bounds of runs",
                        description="Plot EMA-smoothed task return against task index for each "
                                    "run at or below DIR, with a band across seeds, and the "
                                    "bounds at each meta update into FILE_bounds.png.",
                        epilog=PLOT_EPILOG, formatter_class=fmt)
    pl.add_argument("dirs", metavar="DIR", nargs="+", help="run or group directories")
    pl.add_argument("--out", metavar="FILE.png",
                    help="output PNG (default, for one DIR: DIR/plots/returns.png)")
    pl.add_argument("--ema", type=float, default=None, metavar="W",
                    help="EMA weight, 0 <= W < 1 (default: the paper's 0.99, lowered for runs "
                         "under 1000 tasks to 1 - 10/T so the curve does not lag; 0 = raw)")
    pl.add_argument("--band", choices=("ci95", "std", "0.1std", "none"), default="ci95",
                    help="band across seeds: the 95%% bootstrap interval of the mean over seeds "
                         "(default), +-std, the paper's +-0.1 std, or none")
    pl.add_argument("--title", help="figure title (default: env and task arguments)")
    pl.set_defaults(main=main)


def main(a) -> int:
    from pblrl_jax.runs import console
    from pblrl_jax.viz import plotting

    try:
        paths = plotting.plot_dirs(a.dirs, a.out, ema_weight=a.ema, band=a.band,
                                   title=a.title)
    except (OSError, ValueError) as e:
        print(f"pblrl: error: {flags.os_message(e) if isinstance(e, OSError) else e}",
              file=sys.stderr)
        return 2
    for path in paths:
        console.result(path)
    return 0
