"""Load and validate experiment YAML files into `Config`s plus run settings.

An experiment file is a flat mapping. Any `Config` field may appear at the top level
(`env`, `env_kwargs`, `N`, `alpha`, `horizon`, ...), plus:

  seeds             int >= 1, seeds run side by side (vmapped), ids 0..seeds-1   (default 10)
  seed_ids          "A:B" (0 <= A < B): run seeds A..B-1 only, each with exactly the stream it
                    has in a run of >= B seeds (seed i's key is fold_in(PRNGKey(seed), i)), e.g.
                    one job of an array; seeds is then B - A (`pblrl run --seed-ids A:B`
                    overrides the file's seeds). `pblrl merge` joins such runs into one.
  seed_groups       int >= 1 dividing seeds, or auto: groups of seeds run from threads, at
                    most one per core (default auto: `seed_groups.default`, groups of ~5
                    seeds, >= one per core on a CPU; 1 is one call, G > 1 agrees with it up
                    to float rounding). Resolved when the run starts, on the machine that
                    runs it, and recorded in the run's config.yaml; a stored file without it
                    means 1.
  tasks             int >= 1, tasks per seed                                     (default 2000)
  chunk             int >= 1, tasks per jitted call (results do not depend on it) (default min(tasks, 50))
  checkpoint_every  int >= 1, a multiple of chunk                                (default chunk)
  keep              int >= 1, checkpoints kept                                   (default 3)
  on_diverge        stop | continue: when a seed's state leaves the finite numbers, stop
                    the run (keeping every seed's metrics up to the stop) or mark that seed
                    diverged and go on with the others                           (default stop)
  episodes          {cost: int, finetune: int, per_update: int}: short names for
                    cost_episodes, finetune_episodes, episodes_per_update
  method            a method name, or a list of them (each runs into DIR/<method>)
  sweep             {key: [v1, v2, ...], ...}: a grid over Config keys (or env_kwargs.X);
                    each point runs into DIR/key=v (DIR/<method>/key=v with a method list).
                    Or a list of points [{key: v, ...}, ...] with the same keys, run as
                    given (a design that is not a full grid, e.g. an orthogonal array)
  preset            "default" (Config's defaults) or "paper" (config.PAPER: the paper's SGD,
                    lr 1e-4, sum reduction, standard-normal init); explicit keys win
  description       free text, kept in the run's config.yaml
  logger            [tensorboard, wandb, csv]: experiment tracking, written from the driver's
                    chunk hook into DIR/tracking/ (`tracking.py`); not part of the identity
  plugins           [module, ./file.py, ...]: a user's modules imported first, so the methods
                    and families they register can be named (docs/EXTENDING.md)
  task, reward_range  short for env_kwargs.task / env_kwargs.reward_range (gymnax/<id> envs)

`load(path, overrides)` returns an `Experiment` holding one `RunSpec` per grid point; every
point is validated by `Config`'s own checks before anything runs. Errors are `ConfigError`s
naming the file (or, for a value given on the command line, its flag), the key, the value and
what is allowed. A file's `parallel_tasks` and `checkpoint_every`, batching choices, are fitted
to the command line's tasks, chunk and windows, each change a note (`Experiment.notes`).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import os
import re
from typing import Any, Iterable, Optional

import yaml

from pblrl_jax.core import config as config_mod
from pblrl_jax.core.checks import is_int as _is_int
from pblrl_jax.core.config import Config
from pblrl_jax.runs import seed_groups
from pblrl_jax.runs.errors import ConfigError
from pblrl_jax.runs.runformat import ON_DIVERGE, RUN_DEFAULTS, RunSpec, seed_range_value, stored_mapping


def config_keys() -> tuple:
    """The flat `Config` keys: the run-wide fields and every registered method's options (a
    plug-in's too, once imported)."""
    from pblrl_jax.core import methods

    return tuple(k for k in config_mod.FIELDS if k != "options") + tuple(methods.option_keys())


EXTRA_KEYS = ("episodes", "sweep", "preset", "description", "plugins", "task", "reward_range",
              "logger")
ENV_KWARG_KEYS = ("task", "reward_range")  # top-level shorthands for env_kwargs.<key>


def allowed_keys() -> tuple:
    """Every top-level key an experiment file may hold."""
    return tuple(sorted(set(config_keys()) | set(RUN_DEFAULTS) | set(EXTRA_KEYS)))

EPISODE_KEYS = {"cost": "cost_episodes", "finetune": "finetune_episodes",
                "per_update": "episodes_per_update"}
PRESETS = ("default", "paper")
DEFAULT_CHUNK = 50


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads `1e-4` as a float (YAML 1.1 wants `1.0e-4`) and refuses a
    key given twice in one mapping (plain YAML silently keeps the last)."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key!r} (first at line {seen[key] + 1})",
                        key_node.start_mark)
                seen[key] = key_node.start_mark.line
            except TypeError:  # an unhashable key: let SafeLoader report it
                pass
        return super().construct_mapping(node, deep=deep)


# YAML 1.1 reads `2:4` as the base-60 integer 124: drop that form of int, so a seed range
# (`seed_ids: 2:4`, `--set seed_ids=2:4`) stays the string it reads as.
_Loader.yaml_implicit_resolvers = {
    ch: [(tag, rx) for tag, rx in rs if tag != "tag:yaml.org,2002:int"]
    for ch, rs in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:int",
    re.compile(r"""^(?:[-+]?0b[0-1_]+
                    |[-+]?0[0-7_]+
                    |[-+]?(?:0|[1-9][0-9_]*)
                    |[-+]?0x[0-9a-fA-F_]+)$""", re.X),
    list("-+0123456789"))
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                    |\.[0-9_]+(?:[eE][-+][0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def parse_value(text: str) -> Any:
    """A `--set` value, read as YAML (`0.5` -> float, `[25, 50]` -> list, `pblrl` -> str)."""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError:
        return text


# `logger:` names (the writers are tracking.py's).
LOGGERS = ("tensorboard", "wandb", "csv")


def check_loggers(value, source: str = "logger") -> tuple:
    """`logger:` as given (a name, a list of names, None or []) -> a tuple of distinct names in
    `LOGGERS`, or a one-line ConfigError naming the value and what is allowed."""
    if value is None:
        return ()
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"{source}: logger={value!r} is invalid: allowed a list of "
                          f"{list(LOGGERS)}")
    out = []
    for n in names:
        for part in (p.strip() for p in n.split(",")):
            if part not in LOGGERS:
                raise ConfigError(f"{source}: logger={part!r} is invalid: allowed one or more "
                                  f"of {list(LOGGERS)}")
            if part not in out:
                out.append(part)
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A loaded experiment file: its mapping (after overrides) and its grid of runs."""

    source: str
    doc: dict
    runs: tuple
    grouped: bool  # True when `method` is a list or `sweep` is given: runs go to subdirs
    notes: tuple = ()  # one line each: a batching choice adjusted to the command line's values


def _err(source: str, msg: str) -> ConfigError:
    return ConfigError(f"{source}: {msg}")


class _Bad(ConfigError):
    """A bad value's one line, with its key, value and what is allowed apart: `parse` names
    the command-line flag instead of the file where the value came from there (`given`)."""

    def __init__(self, source: str, key: str, value: Any, allowed: str):
        super().__init__(f"{source}: config {key}={value!r} is invalid: allowed {allowed}")
        self.key, self.value, self.allowed = key, value, allowed


def _bad(source: str, key: str, value: Any, allowed: str) -> ConfigError:
    return _Bad(source, key, value, allowed)


def given_on_command_line(overrides: Iterable[str] = (), settings: Optional[dict] = None) -> dict:
    """{key: the flag that gave it}: "--seeds 0" for a typed setting (`settings`, the CLI's
    --seeds / --tasks / --chunk / ...), "--set N=0" for an override (its top-level key, and
    the flat key an `episodes.<name>` sets)."""
    out = {}
    for item in overrides or ():
        key = item.split("=", 1)[0].strip()
        parts = key.split(".")
        out[parts[0]] = f"--set {item}"
        if parts[0] == "episodes" and len(parts) > 1 and parts[1] in EPISODE_KEYS:
            out[EPISODE_KEYS[parts[1]]] = f"--set {item}"
    for key, v in (settings or {}).items():
        if v is not None:
            shown = " ".join(map(str, v)) if isinstance(v, (list, tuple)) else v
            out[key] = f"--{key.replace('_', '-')} {shown}"
    return out


def _blamed(e: "_Bad", given: dict) -> ConfigError:
    """`e` naming the command-line flag its key came from (`given`), or `e` as it is."""
    flag = given.get(re.split(r"[.\[]", str(e.key))[0])
    if flag is None:
        return e
    if flag.startswith("--set ") or flag != f"--{str(e.key).replace('_', '-')} {e.value}":
        return ConfigError(f"{flag}: config {e.key}={e.value!r} is invalid: allowed {e.allowed}")
    return ConfigError(f"{flag} is invalid: allowed {e.allowed}")


def _check_known(source: str, keys: Iterable[str], allowed: Iterable[str], where: str = "") -> None:
    allowed = sorted(allowed)
    for k in keys:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), allowed, n=1)
            hint = f" (did you mean {where + close[0]!r}?)" if close else ""
            raise _err(source, f"unknown key {where + str(k)!r}{hint}; allowed: {allowed}")


def apply_overrides(doc: dict, overrides: Iterable[str], source: str = "--set") -> dict:
    """Applies `key=value` strings (dotted keys reach into mappings: `env_kwargs.s=0.5`)."""
    doc = copy.deepcopy(doc)
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. --set N=25")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        if not key or not all(parts):
            raise ConfigError(f"--set {item!r}: empty key")
        _check_known(f"--set {item}", [parts[0]], allowed_keys())
        node = doc
        for p in parts[:-1]:
            if node.get(p) is None:
                node[p] = {}
            if not isinstance(node[p], dict):
                raise ConfigError(f"--set {item!r}: {p!r} is not a mapping")
            node = node[p]
        node[parts[-1]] = parse_value(text)
    return doc


def read_yaml(path: str) -> dict:
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: no such config file")
    try:
        with open(path) as f:
            doc = yaml.load(f, Loader=_Loader)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {' '.join(str(e).split())}") from None
    if doc is None or doc == {}:
        raise ConfigError(f"{path}: the file is empty; an experiment names at least its env "
                          "(see experiments/default.yaml)")
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys, got "
                          f"{type(doc).__name__}")
    return doc


def load(path: str, overrides: Iterable[str] = (), settings: Optional[dict] = None) -> Experiment:
    """Reads an experiment file, applies `--set` strings and typed `settings` (e.g. the CLI's
    `{"seeds": 2, "tasks": 100}`, set as they are), and expands and validates it."""
    raw = read_yaml(path)
    _load_plugins(path, raw.get("plugins"))  # first: their methods' option keys are known
    doc = apply_settings(apply_overrides(raw, overrides), settings)
    if doc.get("seed_ids") != raw.get("seed_ids") and doc.get("seeds") == raw.get("seeds"):
        doc.pop("seeds", None)  # a seed range given now sets the seed count: the file's goes
    return parse(doc, source=path, given=given_on_command_line(overrides, settings))


def apply_settings(doc: dict, settings: Optional[dict]) -> dict:
    """Top-level keys set to typed values (None values are skipped)."""
    doc = copy.deepcopy(doc)
    for key, v in (settings or {}).items():
        if v is not None:
            _check_known("settings", [key], allowed_keys())
            doc[key] = v
    return doc


def _run_int(source: str, doc: dict, key: str, default):
    v = doc.get(key, default)
    if v is None:
        return None
    if not _is_int(v) or v < 1:
        raise _bad(source, key, v, "an integer >= 1")
    return v


def sweep_grid(source: str, sweep: Any) -> dict:
    """The `sweep:` block's mapping form checked: {key: [values]} with Config keys or
    env_kwargs.<arg>."""
    if not isinstance(sweep, dict) or not sweep:
        raise _bad(source, "sweep", sweep, "a mapping {key: [values, ...]}, e.g. {N: [25, 50]}, "
                   "or a list of points [{key: value, ...}, ...]")
    for key, values in sweep.items():
        _check_sweep_key(source, key, values)
        if not isinstance(values, list) or not values:
            raise _bad(source, f"sweep.{key}", values, "a non-empty list of values")
        if len(set(map(repr, values))) != len(values):
            raise _bad(source, f"sweep.{key}", values, "a list without repeats")
    return {str(k): list(v) for k, v in sweep.items()}


def sweep_points(source: str, sweep: Any) -> list:
    """The runs of a `sweep:` block, in order: a mapping's grid (the product of its axes, the
    last key varying fastest) or a list of points as given, each a {key: value} mapping with
    the same keys, no point twice."""
    if not isinstance(sweep, list):
        return config_mod.grid_product(sweep_grid(source, sweep))
    if not sweep:
        raise _bad(source, "sweep", sweep, "a non-empty list of points [{key: value, ...}, ...]")
    keys = None
    for i, point in enumerate(sweep):
        if not isinstance(point, dict) or not point:
            raise _bad(source, f"sweep[{i}]", point, "a mapping {key: value, ...}")
        for key, value in point.items():
            _check_sweep_key(source, key, value)
            if isinstance(value, (list, dict)):
                raise _bad(source, f"sweep[{i}].{key}", value, "one value (a point, not an axis)")
        if keys is None:
            keys = list(point)
        elif sorted(point) != sorted(keys):
            raise _bad(source, f"sweep[{i}]", point, f"a point with the keys of sweep[0]: {keys}")
    points = [{str(k): p[k] for k in keys} for p in sweep]
    seen = [repr(sorted(p.items())) for p in points]
    for i, r in enumerate(seen):
        if r in seen[:i]:
            raise _bad(source, f"sweep[{i}]", sweep[i], "a point not already in the list")
    return points


def add_grid(source: str, sweep: Any, grid: dict) -> Any:
    """A `sweep:` block (None, a mapping or a list of points) with `pblrl sweep`'s --grid axes
    {key: [values]} added: a mapping gains them as axes, a list's points are each crossed with
    their product (point-major). A key in both is refused."""
    if isinstance(sweep, list):
        points = sweep_points(source, sweep)
        for key in grid:
            if key in points[0]:
                raise ConfigError(f"--grid {key!r} is also in {source}'s sweep points")
        return [dict(p, **q) for p in points for q in config_mod.grid_product(grid)]
    out = dict(sweep or {})
    for key, values in grid.items():
        if key in out:
            raise ConfigError(f"--grid {key!r} is also in {source}'s sweep block")
        out[key] = values
    return out


def _check_sweep_key(source: str, key: Any, value: Any) -> None:
    top, keys = str(key).split(".")[0], config_keys()
    if key == "method":
        raise _err(source, "sweep over method: give method as a list instead")
    if top not in keys or ("." in str(key) and top != "env_kwargs"):
        allowed = [k for k in keys if k != "method"] + ["env_kwargs.<arg>"]
        raise _bad(source, f"sweep.{key}", value, f"a sweep over one of {allowed}")


def point_name(point: dict) -> str:
    """The sub-directory of one sweep point: "N=25", "beta=0.01,lam=0.2" (the same for
    `pblrl run` and `pblrl sweep`)."""
    def fmt(v):
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ",".join(f"{k}={fmt(v)}" for k, v in point.items())


def parse(doc: dict, source: str = "<config>", given: Optional[dict] = None) -> Experiment:
    """Maps a mapping (see the module doc) onto `Config`s and run settings: one `RunSpec` per
    method x sweep point. Values are checked by `Config`'s own validator (and the method's).
    `given`: the keys set on the command line ({key: flag}, `given_on_command_line`): a bad
    value there is blamed on its flag, not on the file, and `parallel_tasks` (a batching
    choice) is fitted to them (`_fit_blocks`)."""
    given = given or {}
    try:
        return _parse(doc, source, given)
    except _Bad as e:
        raise _blamed(e, given) from None


def _parse(doc: dict, source: str, given: dict) -> Experiment:
    plugins = _load_plugins(source, doc.get("plugins"))  # first: their option keys are known
    _check_known(source, doc, allowed_keys())
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise _bad(source, "description", description, "a string")
    logger = check_loggers(doc.get("logger"), source)
    base = _config_base(source, doc)
    methods, method_list = _method_list(source, doc)
    grid = [{}] if doc.get("sweep") is None else sweep_points(source, doc["sweep"])
    settings, notes = _run_settings(source, doc, given)
    fit = "parallel_tasks" not in given and any(
        k in given for k in ("tasks", "chunk", "sweep", *config_keys()))

    runs = []
    for m in methods:
        for point in grid:
            d = _for_method(base, m, methods if method_list else [m])
            for key, v in point.items():
                if key.startswith("env_kwargs."):
                    d.setdefault("env_kwargs", {})[key.split(".", 1)[1]] = v
                else:
                    d[key] = v
            name = "/".join(p for p in ([str(m)] if method_list else []) + [point_name(point)]
                            if p)
            where = f"{source}" + (f" [{name}]" if name else "")
            config = _fit_blocks(d, where, settings, fit)
            if config.parallel_tasks != d.get("parallel_tasks", config.parallel_tasks):
                notes.append(f"{source}: parallel_tasks {d['parallel_tasks']} -> "
                             f"{config.parallel_tasks}, so that tasks={settings['tasks']}, "
                             f"chunk={settings['chunk']} and every window are whole blocks (a "
                             "batching choice: the metrics equal those of any other up to float "
                             "rounding; --set parallel_tasks=B picks another)")
            runs.append(RunSpec(config=config, name=name, description=description,
                                plugins=plugins, logger=logger, **settings))
    return Experiment(source=source, doc=doc, runs=tuple(runs),
                      grouped=method_list or doc.get("sweep") is not None,
                      notes=tuple(dict.fromkeys(notes)))


def _fit_blocks(d: dict, where: str, settings: dict, fit: bool) -> Config:
    """The `Config` of one run, its tasks and chunk checked to be whole blocks of
    `parallel_tasks` B. `fit` (B from the file, other values from the command line): a B
    that does not divide them, or a window (N), is lowered to its largest divisor that does,
    since B is only how many of a window's tasks run side by side; otherwise refused."""
    b = d.get("parallel_tasks", 1)
    if fit and _is_int(b) and b > 1:
        for c in (x for x in range(b, 0, -1) if b % x == 0):
            if settings["tasks"] % c or settings["chunk"] % c:
                continue
            try:
                return _make_config(dict(d, parallel_tasks=c), where)
            except _Bad as e:
                if e.key != "parallel_tasks" or c == 1:
                    raise
    config = _make_config(d, where)
    b = config.parallel_tasks
    for key in ("tasks", "chunk"):
        if settings[key] % b:
            raise _bad(where, key, settings[key], f"a multiple of parallel_tasks={b}")
    return config


def _config_base(source: str, doc: dict) -> dict:
    """The flat config keys every run of the file shares: the preset's, `episodes:`'s, the
    file's own config keys and the env_kwargs shorthands (not `method`, nor a sweep's)."""
    base: dict = {}
    preset = doc.get("preset", "default")
    if preset not in PRESETS:
        raise _bad(source, "preset", preset, f"one of {PRESETS}")
    if preset == "paper":
        base.update(config_mod.PAPER)

    episodes = doc.get("episodes")
    if episodes is not None:
        if not isinstance(episodes, dict):
            raise _bad(source, "episodes", episodes,
                       "a mapping like {cost: 10, finetune: 10, per_update: 2}")
        _check_known(source, episodes, EPISODE_KEYS, where="episodes.")
        for short, full in EPISODE_KEYS.items():
            if short in episodes:
                if full in doc:
                    raise _err(source, f"episodes.{short} and {full} both given; keep one")
                base[full] = episodes[short]

    for k in config_keys():
        if k in doc and k != "method":
            base[k] = doc[k]
    if "env_kwargs" in base:
        if base["env_kwargs"] is None:
            base["env_kwargs"] = {}
        if not isinstance(base["env_kwargs"], dict):
            raise _bad(source, "env_kwargs", base["env_kwargs"],
                       "a mapping of task arguments, e.g. {s: 0.1}")

    for key in ENV_KWARG_KEYS:
        if key in doc:
            if key in (doc.get("env_kwargs") or {}):
                raise _err(source, f"{key} and env_kwargs.{key} both given; keep one")
            base.setdefault("env_kwargs", {})
            base["env_kwargs"] = dict(base["env_kwargs"] or {}, **{key: doc[key]})
    return base


def _method_list(source: str, doc: dict) -> tuple[list, bool]:
    """(the methods to run, whether `method` was a list: each then runs into DIR/<method>)."""
    methods = doc.get("method", config_mod.DEFAULT_METHOD)
    if not isinstance(methods, list):
        return [methods], False
    if not methods or len(set(map(str, methods))) != len(methods):
        raise _bad(source, "method", methods, "a non-empty list of methods without repeats")
    return methods, True


def _run_settings(source: str, doc: dict, given: dict) -> tuple[dict, list]:
    """(the `RunSpec` fields besides the config that every run of the file shares: seeds, seed
    range, tasks, chunking, checkpoints, seed groups, on_diverge, checked and resolved; the
    notes on what was fitted to the command line's values)."""
    seeds = _run_int(source, doc, "seeds", RUN_DEFAULTS["seeds"])
    seed_start = 0
    if doc.get("seed_ids") is not None:
        rng = seed_range_value(doc["seed_ids"])
        if rng is None:
            raise _bad(source, "seed_ids", doc["seed_ids"],
                       "A:B with integers 0 <= A < B (seeds A..B-1), e.g. 0:5")
        if "seeds" in doc and doc["seeds"] != rng[1] - rng[0]:
            flags = [given[k] for k in ("seeds", "seed_ids") if k in given]
            where = ", ".join(flags) if len(flags) == 2 else ", ".join([source] + flags)
            raise ConfigError(f"{where}: seeds={doc['seeds']} and seed_ids={doc['seed_ids']} "
                              f"({rng[1] - rng[0]} seeds) disagree; give one of them")
        seed_start, seeds = rng[0], rng[1] - rng[0]
    tasks = _run_int(source, doc, "tasks", RUN_DEFAULTS["tasks"])
    chunk = _run_int(source, doc, "chunk", None) or min(tasks, DEFAULT_CHUNK)
    ckpt = _run_int(source, doc, "checkpoint_every", None) or chunk
    keep = _run_int(source, doc, "keep", RUN_DEFAULTS["keep"])
    # auto stays auto here: it is resolved when the run starts (`seed_groups.resolve`).
    groups = seed_groups.parse(doc.get("seed_groups", RUN_DEFAULTS["seed_groups"]))
    if groups is None:
        raise _bad(source, "seed_groups", doc["seed_groups"], "an integer >= 1 or auto")
    if groups != seed_groups.AUTO and seeds % groups:
        raise _bad(source, "seed_groups", groups, f"auto or a divisor of seeds={seeds}")
    notes = []
    if ckpt % chunk and "chunk" in given and "checkpoint_every" not in given:
        # The file's checkpoint spacing, a batching choice, rounded up to whole chunks.
        notes.append(f"{source}: checkpoint_every {ckpt} -> {-(-ckpt // chunk) * chunk}, a "
                     f"multiple of chunk={chunk} (when checkpoints are taken, not what is "
                     "computed)")
        ckpt = -(-ckpt // chunk) * chunk
    if ckpt % chunk:
        raise _bad(source, "checkpoint_every", ckpt, f"a multiple of chunk={chunk}")
    on_diverge = doc.get("on_diverge", RUN_DEFAULTS["on_diverge"])
    if on_diverge not in ON_DIVERGE:
        raise _bad(source, "on_diverge", on_diverge, " or ".join(ON_DIVERGE))
    return dict(seeds=seeds, tasks=tasks, chunk=chunk, checkpoint_every=ckpt, keep=keep,
                seed_groups=groups, on_diverge=on_diverge, seed_start=seed_start), notes


def _for_method(base: dict, method: str, listed: list) -> dict:
    """The config keys of one method of a method list: the options of the other listed methods
    dropped (`method: [pblrl, maml]` with `maml_order: 1` sets MAML's order only)."""
    from pblrl_jax.core import methods

    owners = methods.option_keys()
    d = {k: copy.deepcopy(v) for k, v in base.items()
         if owners.get(k) in (None, method) or owners[k] not in listed}
    d["method"] = method
    return d


def _load_plugins(source: str, specs: Any) -> tuple:
    """Imports the experiment's plugins; returns them resolved (see pblrl_jax.runs.plugins)."""
    from pblrl_jax.runs import plugins

    if specs is None:
        return ()
    if not isinstance(specs, list) or not all(isinstance(p, str) and p for p in specs):
        raise _bad(source, "plugins", specs, "a list of module names or .py paths")
    base_dir = os.path.dirname(os.path.abspath(source)) if os.path.isfile(source) else os.getcwd()
    out = []
    for p in specs:
        resolved = plugins.resolve(p, base_dir)
        try:
            plugins.load(resolved)
        except Exception as e:  # an import error in the user's module: name it, one line
            raise _err(source, f"plugin {p!r} could not be imported: "
                               f"{type(e).__name__}: {e}") from None
        out.append(resolved)
    return tuple(out)


def _make_config(d: dict, where: str) -> Config:
    from pblrl_jax.core.checks import BadValue

    try:
        return Config.from_dict(d)
    except BadValue as e:  # its key, so that a flag that gave it can be named
        raise _Bad(where, e.key, e.value, e.allowed) from None
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from None


def load_run_spec(path: str, stored: bool = False) -> RunSpec:
    """Reads a resolved config.yaml (one run, no method list, no sweep). `stored`: the file was
    written by a run (a run directory's), so a key it lacks means its value at the time
    (`stored_mapping`), not today's default."""
    d = read_yaml(path)
    exp = parse(stored_mapping(d) if stored else d, source=path)
    if exp.grouped or len(exp.runs) != 1:
        raise ConfigError(f"{path}: a run's config.yaml must describe one run "
                          "(no method list, no sweep)")
    return exp.runs[0]
