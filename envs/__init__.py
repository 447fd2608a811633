"""Lifelong task families with the gymnax API. `envs.make(name, **task_kwargs)`."""

from envs.family import TaskFamily
from envs.registry import make, names, task_kwargs

__all__ = ["TaskFamily", "make", "names", "task_kwargs"]
