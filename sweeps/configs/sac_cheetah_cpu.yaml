# The SAC check: SAC on cheetah-run's own reward, CPU preset (256x2 nets, batch 256,
# lr 5e-4, bf16), one update per env step, 100k steps, evaluated every 10k steps over 10 episodes.
#   flora train sweeps/configs/sac_cheetah_cpu.yaml --set seed=0
mode: online
env: {name: cheetah-run}
agent: {preset: cpu}
online:
  reward: original
  steps: 100000
  seed_steps: 1000
  eval_every: 10000
  eval_episodes: 10
