"""The front ends of the `pblrl` subcommands: `run` (run and resume), `sweep`, `certify` and
`info`. Each reads and writes run directories through `pblrl_jax.runs.rundir`, runs the loop through
`pblrl_jax.runs.driver` and reports user errors as `pblrl_jax.runs.errors.PblrlError`s."""
