"""`pblrl list`: what can be named in an experiment file: the task families (`env:`), the
methods (`method:`) and the experiment files, each with a one-line description and its options
with their defaults (a family's task arguments, a method's own keys, a file's main settings),
read from where each is defined: the family registry, the method registry, the YAML files."""

from __future__ import annotations

import glob
import inspect
import os
import re

WHAT = ("families", "methods", "experiments")

LIST_EPILOG = """\
examples:
  pblrl list                      # families, methods and experiments
  pblrl list families             # env: names and their task arguments
  pblrl list methods --json
  pblrl list experiments --dir my_experiments
gymnax/<id> (any gymnax environment) and brax/<name> are families too (docs/CONFIG.md), and
a plug-in's families and methods are listed once its module is imported (`plugins:`).
"""


def first_sentence(doc) -> str:
    """A docstring's first sentence on one line (up to a ". " before a capital, so "et al. 2017"
    goes on), and of it the part before its first "; "."""
    para = " ".join((inspect.cleandoc(doc or "").split("\n\n") or [""])[0].split())
    end = re.search(r"\.(?= [A-Z`])", para)
    para = para[:end.end()] if end else para
    return para.split("; ")[0]


def families() -> list[dict]:
    """[{name, description, options}] of the registered task families, in registration
    order; options are the task arguments with their defaults (`registry.task_kwargs`)."""
    from envs import registry

    out = []
    for name in registry.names():
        try:
            f = registry.factory(name)
            doc, options = first_sentence(f.__doc__), registry.task_kwargs(name)
        except Exception as e:  # a family whose module does not import here (a missing extra)
            doc, options = f"(cannot be imported here: {type(e).__name__}: {e})", {}
        out.append({"name": name, "description": doc, "options": options})
    return out


def methods() -> list[dict]:
    """[{name, description, options, has_bound, uses_window, parallel}] of the registered
    methods; options are the method's own flat keys with their defaults."""
    from pblrl_jax.core import methods as registry

    out = []
    for name, m in registry.REGISTRY.items():
        module = inspect.getmodule(m.task_step)
        out.append({"name": name, "description": first_sentence(module.__doc__ if module else ""),
                    "options": m.options.defaults(), "has_bound": m.has_bound,
                    "uses_window": m.uses_window, "parallel": m.parallel})
    return out


SHOWN = ("env", "env_kwargs", "method", "N", "sweep", "seeds", "tasks", "horizon",
         "parallel_tasks", "preset", "plugins")


def experiments(directory: str) -> list[dict]:
    """[{name, path, description, options}] of the experiment files in `directory`; options
    are the file's main settings as written (env, method, N, sweep, seeds, tasks, ...)."""
    from pblrl_jax.runs import experiment_file
    from pblrl_jax.runs.errors import ConfigError

    out = []
    for path in sorted(glob.glob(os.path.join(directory, "*.yaml"))):
        try:
            doc = experiment_file.read_yaml(path)
        except ConfigError as e:
            doc = {"description": f"(not readable: {e})"}
        out.append({"name": os.path.splitext(os.path.basename(path))[0], "path": path,
                    "description": str(doc.get("description", "")),
                    "options": {k: doc[k] for k in SHOWN if k in doc}})
    return out


def default_dir() -> str:
    """experiments/ in the working directory, else the one beside the installed package (a
    checkout's)."""
    if os.path.isdir("experiments"):
        return "experiments"
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return os.path.join(here, "experiments")


def _value(v) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def format_list(listed: dict) -> str:
    blocks = []
    for what, rows in listed.items():
        lines = [f"{what} ({len(rows)}):"]
        width = max((len(r["name"]) for r in rows), default=0)
        for r in rows:
            lines.append(f"  {r['name']:<{width}}  {r['description']}")
            if r["options"]:
                opts = ", ".join(f"{k}={_value(v)}" for k, v in r["options"].items())
                lines.append(f"  {'':<{width}}  options: {opts}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def register(sub, fmt) -> None:
    """`pblrl list`'s flags."""
    p = sub.add_parser("list", help="list the task families, methods and experiment files",
                       description="List what an experiment file can name: task families "
                                   "(env:), methods (method:) and the experiment files, each "
                                   "with a one-line description and its options (defaults).",
                       epilog=LIST_EPILOG, formatter_class=fmt)
    p.add_argument("what", nargs="*", metavar="WHAT",
                   help=f"any of {', '.join(WHAT)} (default all)")
    p.add_argument("--dir", metavar="DIR",
                   help="the experiment files' folder (default experiments/, here or beside "
                        "the package)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(main=main)


def main(a) -> int:
    from pblrl_jax.runs import console, rundir
    from pblrl_jax.runs.errors import ConfigError

    wanted = a.what or list(WHAT)
    for w in wanted:
        if w not in WHAT:
            raise ConfigError(f"pblrl list {w!r} is invalid: allowed any of {list(WHAT)}")
    directory = a.dir or default_dir()
    if "experiments" in wanted and a.dir and not os.path.isdir(a.dir):
        raise ConfigError(f"--dir {a.dir}: no such directory")
    make = {"families": families, "methods": methods,
            "experiments": lambda: experiments(directory)}
    listed = {w: make[w]() for w in WHAT if w in wanted}
    console.result(rundir.to_json(listed) if a.json else format_list(listed))
    return 0
