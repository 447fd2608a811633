# Figure 4 of the paper: LunarLander-Goal (landing target x_goal ~ U(-1, 1)), N = 50, PB-LRL
# against single-task and MAML; the paper plots a +-0.1 std band: `pblrl plot ... --band 0.1std`.
#
# NOT RUNNABLE YET: the env `lunarlander-goal` does not exist in envs/ yet (DESIGN.md 4, 4b).
# Until it lands, loading this file fails validation with
#   config env='lunarlander-goal' is invalid: allowed one of [...]
# Its env_kwargs and horizon follow the env's planned interface and may need editing then.
description: Fig. 4 LunarLander-Goal, N=50 (needs env lunarlander-goal)
env: lunarlander-goal
env_kwargs: {}
method: [pblrl, single_task, maml]
N: 50
seeds: 10
tasks: 2000
horizon: 1000
episodes: {cost: 10, finetune: 10}
chunk: 50
checkpoint_every: 100
