# A recipe pilot on validation episodes only (docs/agents.md, "Five decisions a second"):
# PPO on the task where the clear-range rule beat the slowed blind rules at equal speed
# (two stalled cars, five decisions a second, target speeds down to 0), trained on a mix
# with fog twice and LiDAR dropout three times as often, evaluated on 100 uniform-mix
# episodes of that study's validation seed 3001. At 5 Hz an episode is 200 decisions, so
# 100,000 steps are 500 episodes (the 1 Hz recipe's 25,000 steps were 625).
#
#   mcff agent sweep --config studies/sweeps/stalled_5hz_pilot.yaml \
#       --out ROOT/stalled_5hz_pilot --num-cpus 2 --resume

seeds: [0, 1, 2]

train:
  algo: ppo
  timesteps: 100000
  gamma: 0.99
  weather: mix
  env_kwargs:
    weather_mix_weights: [1, 2, 1, 1, 1, 3]
    stalled_vehicles: 2
    policy_frequency_hz: 5
    target_speeds_mps: [0, 5, 10, 15, 20, 25, 30]
  eval_freq: 10000
  checkpoint_freq: 5000

eval:
  presets: [mix]
  episodes: 100
  seed: 3001
  env_kwargs:             # the uniform mix
    stalled_vehicles: 2
    policy_frequency_hz: 5
    target_speeds_mps: [0, 5, 10, 15, 20, 25, 30]

variants:
  mcff-clear:
    perception: mcff
  blind:
    perception: blind
