"""The front ends of the `pblrl` subcommands: `run` (run and resume), `sweep`, `certify` and
`info`. Each reads and writes run directories through `pblrl_jax.rundir`, runs the loop through
`pblrl_jax.driver` and reports user errors as `pblrl_jax.errors.PblrlError`s."""
