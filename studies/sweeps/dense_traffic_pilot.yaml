# A recipe pilot on validation episodes only (docs/agents.md, "Denser traffic"): the
# study's recipe (PPO, gamma 0.99, 25,000 steps, fog twice and LiDAR dropout three times
# as often) trained in the denser traffic it is then evaluated in (vehicles_density 1.5),
# evaluated on 100 uniform-mix episodes of the study's validation seed 1 at that density.
#
#   mcff agent sweep --config studies/sweeps/dense_traffic_pilot.yaml \
#       --out ROOT/dense_traffic_pilot --num-cpus 2 --resume

seeds: [0, 1, 2]

train:
  algo: ppo
  timesteps: 25000
  gamma: 0.99
  weather: mix
  env_kwargs: {weather_mix_weights: [1, 2, 1, 1, 1, 3], vehicles_density: 1.5}
  eval_freq: 5000
  checkpoint_freq: 2500

eval:
  presets: [mix]
  episodes: 100
  seed: 1
  env_kwargs: {vehicles_density: 1.5}   # the uniform mix, at the training density

variants:
  mcff-clear:
    perception: mcff
  blind:
    perception: blind
