# mcff agent sweep --config examples/sweep.yaml [--address HOST:6379] [--resume]
#
# Every variant is trained once per seed (agents.train.TrainConfig) and its final policy
# evaluated (agents.evaluate.EvalConfig); runs go to out/<variant>/seed<S>/ and the
# table to out/sweep.csv and out/sweep.md. Format: docs/agents.md, "Sweeps".

out: runs/sweep            # --out overrides it
seeds: [0, 1, 2]           # training seeds

train:                     # TrainConfig fields of every variant (a variant overrides them)
  algo: ppo
  timesteps: 25000
  gamma: 0.99
  weather: mix
  eval_freq: 5000
  checkpoint_freq: 2500    # how much an interrupted run has to redo on --resume
  # the sweep's own defaults: n_envs 1, vec_env dummy (a run holds one CPU), no progress bar

eval:                      # EvalConfig fields of every variant
  presets: [mix]
  episodes: 100
  seed: 1                  # the same episodes for every run (common random numbers)

variants:
  mcff:
    perception: mcff
  blind:
    perception: blind
  mcff-oversampled:        # fog twice and LiDAR dropout three times as often in training...
    perception: mcff
    env_kwargs: {weather_mix_weights: [1, 2, 1, 1, 1, 3]}
    eval:
      env_kwargs: {}       # ...evaluated on the uniform mix (eval env_kwargs replace train's)
