#!/usr/bin/env bash
# The learned-agent comparison of docs/agents.md: the same algorithm, budget and
# seed with each perception, evaluated on the same episode seeds, then one
# compare table. Every figure is read from the JSON this writes under
# $ROOT/agent_eval; a stopped training resumes from its latest checkpoint when
# the script is run again (a finished one is skipped).
#   [ALGO=dqn] [STEPS=15000] [SEED=0] [WEATHER=mix] [EPISODES=50] [EVAL_SEED=0] \
#   [ENV_ARGS="key=value ..."] [TRAIN_ENV_ARGS="key=value ..."] [TRAIN_ARGS="--gamma 0.99 ..."] [TAG=name] \
#     studies/agent_study.sh ROOT [PERCEPTION ...]   (PERCEPTION: mcff blind oracle)
# ENV_ARGS go to gym.make in training and evaluation alike (e.g. a reward
# variant, ENV_ARGS='reward={"collision_weight":-20}' TAG=crash20); TAG names
# such runs apart. TRAIN_ARGS go to mcff agent train only (e.g. TRAIN_ARGS='--gamma 0.99'
# TAG=g99); give such runs a TAG too. TRAIN_ENV_ARGS go to gym.make in training
# only, after ENV_ARGS (e.g. a training mix that oversamples the degraded presets,
# TRAIN_ENV_ARGS='weather_mix_weights=[1,2,1,1,1,3]', evaluated on the uniform mix).
# One env per run (in-process) and one core per run: run two perceptions at once
# on two cores by calling the script twice, one perception each.
set -euo pipefail
ROOT=${1:?usage: $0 ROOT [PERCEPTION ...] (ROOT holds agent_runs/, agent_eval/)}; shift
PERCEPTIONS=${*:-mcff blind}
ALGO=${ALGO:-dqn}; STEPS=${STEPS:-15000}; SEED=${SEED:-0}; WEATHER=${WEATHER:-mix}
EPISODES=${EPISODES:-50}; EVAL_SEED=${EVAL_SEED:-0}; TAG=${TAG:-}
env_args=()
read -r -a env_list <<< "${ENV_ARGS:-}"  # split on blanks, no glob: [20,25,30] is a pattern
for kv in "${env_list[@]}"; do env_args+=(--env-arg "$kv"); done
train_env_args=()
read -r -a train_env_list <<< "${TRAIN_ENV_ARGS:-}"
for kv in "${train_env_list[@]}"; do train_env_args+=(--env-arg "$kv"); done
read -r -a train_args <<< "${TRAIN_ARGS:-}"
RUNS=$ROOT/agent_runs; EVAL=$ROOT/agent_eval
mkdir -p "$RUNS" "$EVAL"
export OMP_NUM_THREADS=1

for perception in $PERCEPTIONS; do
  name=${ALGO}_${perception}_${WEATHER}${TAG:+_$TAG}_s${SEED}_${STEPS}
  dir=$RUNS/$name
  if [ ! -f "$dir/final_model.zip" ]; then
    resume=()
    [ -d "$dir/checkpoints" ] && resume=(--resume)
    mcff agent train --algo "$ALGO" --perception "$perception" --weather "$WEATHER" \
      --timesteps "$STEPS" --seed "$SEED" --out "$dir" --n-envs 1 --dummy-vec-env \
      --eval-freq 5000 --checkpoint-freq 2500 --no-progress "${resume[@]}" "${env_args[@]}" \
      "${train_env_args[@]}" "${train_args[@]}"
  fi
  mcff agent eval --policy "$dir/final_model.zip" --algo "$ALGO" --perception "$perception" \
    --weather "$WEATHER" --episodes "$EPISODES" --seed "$EVAL_SEED" --label "$ALGO $perception s$SEED${TAG:+ $TAG}" \
    --json "$EVAL/$name.json" --no-progress "${env_args[@]}"
done
