"""The `pblrl` subcommands, one module each (`run` also holds `resume`, `info` also `compare`):
`register(subparsers, formatter)` adds its parser, epilog and `main`; `flags` holds the flags
several share. A command reads and writes through `runs/`, `analysis/` and `viz/`, never
through another command."""
