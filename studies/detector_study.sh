#!/usr/bin/env bash
# The detector study of docs/detector.md: data, the four trainings (fusion,
# lidar, camera, fixed NMI), calibration, prediction and evaluation on the
# clear, mix and LiDAR-dropout test sets (the mix also by weather), and Fig. 2. Every figure in the tables is read from
# the JSON this writes under $ROOT/eval. One core per training: ~2 h in all.
#   [SEED=S] studies/detector_study.sh ROOT [RUN ...]   (RUN: shipped fusion lidar camera fixednmi)
# 'shipped' evaluates the packaged default checkpoint without training it.
# SEED (default 0) is the training seed, on the same data; for SEED != 0 the
# files are named <run>_s<SEED>, so runs of several seeds sit side by side.
# EPOCHS and PROPOSAL_EPOCHS (default 8 each) set the schedule; any other
# schedule adds _e<EPOCHS>p<PROPOSAL_EPOCHS> to the names. PROPOSAL_STRIDE=4
# trains the RGB proposal net at stride 4 (the default is 8) and adds _ps4.
# VARIANT=NAME SETS="FIELD=VALUE ..." passes each pair to the training as --set
# (any TrainConfig field, e.g. model.camera.crop_size_px=32) and adds _NAME.
# NMI_BINS=3 places the mondrian edges at the train split's NMI terciles, as the
# shipped checkpoint's calibration did (fused runs only: a single modality's
# NMI is constant, so the lidar and camera runs keep the fixed edges).
# TRAIN_FRAMES=N (default 1500) generates the training data with N frames (same
# seed and weather) in train_mix_fN, trains and calibrates on it, and adds _fN.
set -euo pipefail
ROOT=${1:?usage: $0 ROOT [RUN ...] (ROOT holds data/, runs/, eval/)}; shift
RUNS=${*:-shipped fusion lidar camera fixednmi}
DATA=$ROOT/data; OUT=$ROOT/runs; EVAL=$ROOT/eval; PRED=$ROOT/pred
mkdir -p "$OUT" "$EVAL" "$PRED"
export OMP_NUM_THREADS=1
SEED=${SEED:-0}; EPOCHS=${EPOCHS:-8}; PROPOSAL_EPOCHS=${PROPOSAL_EPOCHS:-8}
PROPOSAL_STRIDE=${PROPOSAL_STRIDE:-}
VARIANT=${VARIANT:-}; SETS=${SETS:-}
TRAIN_FRAMES=${TRAIN_FRAMES:-1500}
TRAIN=train_mix; [ "$TRAIN_FRAMES" = 1500 ] || TRAIN=train_mix_f$TRAIN_FRAMES
if [ -n "$SETS" ] && [ -z "$VARIANT" ]; then echo "SETS needs VARIANT=NAME" >&2; exit 2; fi

gen() {  # folder frames seed weather [splits]
  [ -f "$DATA/$1/ImageSets/test.txt" ] && return 0
  # The documented tables were measured on data cast with pybullet and a road drawn
  # by TinyRenderer: keep it byte for byte.
  mcff sandbox generate --out "$DATA/$1" --frames "$2" --seed "$3" --weather "$4" \
    ${5:+--splits $5} --lidar-caster pybullet --road-renderer tinyrenderer --no-progress \
    --json "$DATA/$1.json"
}
# 'shipped' alone trains nothing, so it needs no training data.
[ "$RUNS" = shipped ] || gen "$TRAIN" "$TRAIN_FRAMES" 1 mix
gen test_clear 300 1001 clear 0,0,1
gen test_mix 300 1002 mix 0,0,1
# The mix holds about 30 LiDAR-dropout frames, too few to tell checkpoints apart
# in the weather where the agents crash: a test set of that weather alone.
gen test_lidar_dropout 300 1003 lidar_dropout 0,0,1
TESTS="clear mix lidar_dropout"

# The mix test set by the weather each frame drew (studies/detector_tables.py --weather).
PRESETS=$(python -c "from mcff_gym.sensing.degradation import WEATHER_PRESETS; print(*WEATHER_PRESETS)")
mkdir -p "$EVAL/weather"
by_weather() {  # run name, folder of its coordinate predictions on test_mix
  for w in $PRESETS; do
    mcff detector eval --data "$DATA/test_mix" --pred "$2" --weather "$w" \
      --json "$EVAL/weather/${1}_mix_$w.json" > /dev/null
  done
}
# Predict and evaluate one calibrated checkpoint on every test set and calibration.
evaluate_run() {  # run name, checkpoint (a path or default)
  for test in $TESTS; do
    for cal in coordinate boxwise mondrian; do
      p=$PRED/${1}_${test}_$cal
      mcff detector predict --data "$DATA/test_$test" --checkpoint "$2" \
        --calibration $cal --out "$p" --overwrite --no-progress
      mcff detector eval --data "$DATA/test_$test" --pred "$p" --json "$EVAL/${1}_${test}_$cal.json" > /dev/null
    done
  done
  by_weather "$1" "$PRED/${1}_mix_coordinate"
}

for run in $RUNS; do
  if [ "$run" = shipped ]; then
    # The packaged checkpoint as it is: no training, its stored calibrators and history.
    evaluate_run shipped default
    mcff detector plot --log default --out "$EVAL/shipped_fig2.png" --json "$EVAL/shipped_fig2.json"
    continue
  fi
  case $run in
    fusion) extra=(); bins=${NMI_BINS:-} ;;
    lidar) extra=(--modalities lidar); bins= ;;
    camera) extra=(--modalities camera); bins= ;;
    fixednmi) extra=(--fixed-nmi 0.5); bins=${NMI_BINS:-} ;;
    *) echo "unknown run $run" >&2; exit 2 ;;
  esac
  [ "$EPOCHS/$PROPOSAL_EPOCHS" = 8/8 ] || run=${run}_e${EPOCHS}p$PROPOSAL_EPOCHS
  if [ -n "$PROPOSAL_STRIDE" ]; then
    extra+=(--proposal-stride "$PROPOSAL_STRIDE"); run=${run}_ps$PROPOSAL_STRIDE
  fi
  if [ -n "$VARIANT" ]; then
    read -r -a pairs <<< "$SETS"  # split on spaces without globbing the JSON brackets
    for pair in "${pairs[@]}"; do extra+=(--set "$pair"); done
    run=${run}_$VARIANT
  fi
  [ "$TRAIN_FRAMES" = 1500 ] || run=${run}_f$TRAIN_FRAMES
  [ "$SEED" = 0 ] || run=${run}_s$SEED
  ckpt=$OUT/mcff_$run.pt
  # --resume continues a run a stopped session left behind (and starts afresh without one).
  [ -f "$OUT/mcff_${run}_train.json" ] || mcff detector train --data "$DATA/$TRAIN" --out "$ckpt" \
    --epochs "$EPOCHS" --proposal-epochs "$PROPOSAL_EPOCHS" --seed "$SEED" "${extra[@]}" --resume \
    --no-progress --json "$OUT/mcff_${run}_train.json"
  # NMI_EDGES sets the mondrian calibrator's interior bin edges (default
  # 0.25,0.5,0.75); the 8-epoch default of 710f2c1 used NMI_EDGES=0.7132,0.7173.
  mcff detector calibrate --data "$DATA/$TRAIN" --checkpoint "$ckpt" --out "$OUT/mcff_${run}_cal.pt" \
    ${NMI_EDGES:+--nmi-edges $NMI_EDGES} ${bins:+--nmi-bins $bins} --no-progress --json "$EVAL/${run}_calibrate.json"
  evaluate_run "$run" "$OUT/mcff_${run}_cal.pt"
  mcff detector plot --log "$OUT/mcff_${run}_log.csv" --out "$EVAL/${run}_fig2.png" --json "$EVAL/${run}_fig2.json"
done
