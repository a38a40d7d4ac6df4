# The agents that drive by what perception certifies (docs/agents.md, the protocol
# declared before any test run): four variants, one recipe, five seeds, each run trained
# and then evaluated once on the declared test episodes (150 uniform-mix episodes of
# evaluation seed 2031) with its final_model.zip.
#
# The recipe is the one docs/agents.md's oversampled-mix note chose on its evaluation
# episodes (PPO, gamma 0.99, 25,000 steps, a training mix with fog twice and LiDAR dropout
# three times as often).
#
#   mcff agent sweep --config studies/sweeps/clear_range_agents.yaml \
#       --out ROOT/clear_range_agents_test --resume
#
# Its evaluation step is the declared `mcff agent eval --weather mix --episodes 150
# --seed 2031` of each run's final policy; the runs' validation evaluation (seed 1) is not
# repeated, since no choice is left that it would inform (the validation runs were
# made with this file at seed 1, before any test run).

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
  seed: 2031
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
