# Figure 5 of the paper: Swimmer-Vel (MuJoCo Swimmer on MJX, target velocity
# v_goal ~ U(0.1, 0.2)), N = 25, 1000 tasks, PB-LRL against single-task and MAML.
#
# NOT RUNNABLE YET (unless envs/ has it by now): the env `swimmer-vel` is being added
# (DESIGN.md 4). Without it, loading this file fails validation with
#   config env='swimmer-vel' is invalid: allowed one of [...]
# env_kwargs follow the env's interface as drafted (v_goal ~ U(v_min, v_max)); horizon 1000 is
# gymnasium Swimmer-v5's episode length. Check both against envs/ when it lands.
description: Fig. 5 Swimmer-Vel, N=25, 1000 tasks (needs env swimmer-vel)
env: swimmer-vel
env_kwargs: {v_min: 0.1, v_max: 0.2}
method: [pblrl, single_task, maml]
N: 25
seeds: 10
tasks: 1000
horizon: 1000
episodes: {cost: 10, finetune: 10}
chunk: 25
checkpoint_every: 50
