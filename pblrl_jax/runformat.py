"""The run format: how a run's config is stored and what identifies it, across versions.

A run directory's config.yaml and its identity (the hash a resume must match) hold a `Config`
flat, in the shape of the first release: one mapping of keys, a method's options among them
(`maml_order: 2`). Options added later are left out while they hold the value that reproduces
a run made before them, so those runs keep their identity and resume:

- `OPTIONAL`: run-wide fields added later, left out at their default;
- `LEGACY`: fields whose default changed, left out at the old value (what a stored file lacking
  them means, `stored_mapping`);
- a method's options are left out at their default, except `FIRST_RELEASE`'s, which every
  stored config holds, whatever its method (the first release's flat Config had them).
"""

from __future__ import annotations

from pblrl_jax.config import Config

# Run-wide fields added after the first release, with their defaults.
OPTIONAL = {"parallel_tasks": 1}
# Fields whose default changed after runs were made: the value a stored config means when it
# lacks the key.
LEGACY = {"kernels": "reference"}
# The options the first release's flat Config held for every method (MAML's), at its defaults.
FIRST_RELEASE = {"maml_order": 2, "maml_lr": 0.1}


def config_mapping(config: Config) -> dict:
    """`config` as a stored config.yaml and the identity hold it: `Config.to_dict` without
    the later options at the values of a run made before them, with `FIRST_RELEASE`'s keys."""
    d = config.to_dict()
    defaults = config.options.defaults()
    own = {k: d.pop(k) for k in defaults}
    out = {k: v for k, v in d.items()
           if not (k in OPTIONAL and v == OPTIONAL[k]) and not (k in LEGACY and v == LEGACY[k])}
    out.update({k: own.get(k, v) for k, v in FIRST_RELEASE.items()})
    out.update({k: v for k, v in own.items() if k not in FIRST_RELEASE and v != defaults[k]})
    return out
