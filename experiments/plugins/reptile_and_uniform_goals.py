"""A plug-in: a lifelong method (Reptile on the policy's initialisation) and a task family
(CartPole-Goal with uniform goals), registered without editing pblrl_jax or envs.

Used by experiments/plugin_example.yaml (`plugins: [plugins/reptile_and_uniform_goals.py]`);
docs/EXTENDING.md walks through it.
"""

from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from envs.cartpole import CartPoleGoal
from envs.family import TaskFamily, check_number
from envs.registry import register_family
from pblrl_jax.core.checks import fail, is_num
from pblrl_jax.core.methods import register_method
from pblrl_jax.core.methods.common import finetune, init_distribution
from pblrl_jax.core.methods.method import MethodConfig


# --- a task family: x_goal ~ U(-width, width) -------------------------------------------------
def cartpole_goal_uniform(max_steps: int = 300, width: float = 0.5) -> TaskFamily:
    """The signature holds the task arguments and their defaults; the body checks them."""
    width = check_number("cartpole-goal-uniform", "width", width, minimum=0.0)
    env = CartPoleGoal()
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key):
        return base.replace(x_goal=jax.random.uniform(key, (), minval=-width, maxval=width))

    return TaskFamily(
        name="cartpole-goal-uniform", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=(0.0, float(max_steps)),  # reward exp(-|x - x_goal|) in (0, 1] per step
        max_steps=max_steps, kwargs={"width": width},  # spaces: read off the env's
    )


# --- a method: Reptile, mu <- mu + lr (theta_finetuned - mu) after each task ------------------
@struct.dataclass
class ReptileConfig(MethodConfig):
    """Reptile's own hyper-parameter, written `reptile_lr` in a config (FLAT_PREFIX + name)."""

    FLAT_PREFIX: ClassVar[str] = "reptile_"
    lr: float = 0.1  # a traced leaf (no pytree_node=False): sweepable with `pblrl sweep`

    def validate(self, run):
        if not is_num(self.lr) or not 0 < self.lr <= 1:
            fail("reptile_lr", self.lr, "a number with 0 < reptile_lr <= 1")
        return self


def reptile_init(ctx, cfg, key):
    """The state: the initialisation mu (f32[d]); the flax init, as PB-LRL's default P."""
    return init_distribution(ctx, cfg, key).mu


def reptile_task_step(ctx, mu, key, env_params, task_index, cfg):
    """Fine-tune mu on the task for all its episodes, then move mu toward the result."""
    n = cfg.cost_episodes + cfg.finetune_episodes
    theta, returns, steps = finetune(ctx, cfg, key, mu, env_params, n)
    mu = mu + cfg.options.lr * (theta - mu)  # a tracer inside the loop
    return mu, {"finetune_returns": returns, "steps": steps}


# Re-importing this module (a test, a notebook) replaces its own registrations.
register_family("cartpole-goal-uniform", cartpole_goal_uniform, overwrite=True)
register_method("reptile", reptile_init, reptile_task_step, options=ReptileConfig,
                overwrite=True)
