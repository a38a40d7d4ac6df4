# The agents that drive by what perception certifies: four variants, same recipe, five seeds.
#
#   mcff agent sweep --config studies/sweeps/clear_range_agents.yaml --out ROOT/clear_range_agents --resume
#
# The recipe is the one docs/agents.md's oversampled-mix note chose on its evaluation
# episodes (PPO, gamma 0.99, 25,000 steps, a training mix with fog twice and LiDAR dropout
# three times as often), evaluated on the uniform mix. The evaluation here is on
# validation episodes (seed 1); the test episodes are declared in docs/agents.md before
# they are run, with `mcff agent eval` on each run's final_model.zip.

seeds: [0, 1, 2, 3, 4]

train:
  algo: ppo
  timesteps: 25000
  gamma: 0.99
  weather: mix
  env_kwargs: {weather_mix_weights: [1, 2, 1, 1, 1, 3]}
  eval_freq: 5000
  checkpoint_freq: 2500

eval:
  presets: [mix]
  episodes: 150
  seed: 1
  env_kwargs: {}           # the uniform mix

variants:
  mcff-clear:              # bounds, NMI, MAU and the certified clear range (the default observation)
    perception: mcff
  mcff-bounds:             # the same detector, the clear range and the sensor condition hidden
    perception: mcff
    hidden_keys: [clear_range, sensor_condition]
  blind:                   # the same detections, every uncertainty feature zeroed
    perception: blind
  oracle:                  # ground-truth boxes and the true clear range
    perception: oracle
