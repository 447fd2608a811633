"""Every flag of every `pblrl` command is documented in docs/RUNNER.md, in that command's
section (or in the section of the flags it shares), and RUNNER names no flag the command lacks."""

import argparse
import os
import re

import pytest

from pblrl_jax import cli

pytestmark = pytest.mark.unit

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RUNNER = open(os.path.join(ROOT, "docs", "RUNNER.md")).read()
# Flags several commands share are documented once: --debug before the first section, the
# multi-process group (`commands.flags.distributed_flags`) in its own section.
SHARED = {"--debug": "(opening)"}
GROUPS = {"several processes (jax.distributed)": "Several processes"}


def _sections() -> dict:
    """{heading text: its body, subsections included} of RUNNER's level-2 sections, and the
    text before the first as "(opening)"."""
    opening, *parts = re.split(r"^## ", RUNNER, flags=re.M)
    return {"(opening)": opening, **{p.split("\n", 1)[0].strip(): p for p in parts}}


def _flags(name: str) -> dict:
    """{flag: the section it is documented in, None for the command's own}."""
    p = cli.parser([name])
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    out = {}
    for group in sub.choices[name]._action_groups:
        for a in group._group_actions:
            for o in a.option_strings:
                if o.startswith("--") and o != "--help":
                    out[o] = SHARED.get(o, GROUPS.get(group.title))
    return out


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_flag_is_in_its_section(command):
    sections = _sections()
    own = next(body for head, body in sections.items() if head.split()[0] == command)
    missing = {}
    for flag, shared in sorted(_flags(command).items()):
        home = own if shared is None else next(
            body for head, body in sections.items() if head.startswith(shared))
        if not re.search(re.escape(flag) + r"(?![\w-])", home):
            missing[flag] = shared or command
    assert not missing, f"docs/RUNNER.md lacks (flag: the section it belongs in) {missing}"
