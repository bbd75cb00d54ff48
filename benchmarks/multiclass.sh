#!/usr/bin/env bash
# Issue 18's three-class measurement, one seed: train a stereo Car,Pedestrian,Cyclist model on
# TRAIN_DATA (1,840 iterations, the cpu preset, one thread), infer val300 of EVAL_DATA with the
# stereo alignment on the class surfaces, evaluate, and break the errors down per class.
#
#   bash benchmarks/multiclass.sh TRAIN_DATA RUN SEED [--set KEY=VALUE ...]
#   e.g. bash benchmarks/multiclass.sh data/kl2k_peds runs/mc/three_ctx 0 \
#            --set model.refine_geometry=true --set model.refine_context=2
#
# EVAL_DATA (default data/kl2k) must hold ImageSets/val300.txt (its first 300 val frames:
# head -300 data/kl2k/ImageSets/val.txt > data/kl2k/ImageSets/val300.txt). Rerunning resumes
# the training from RUN/last.pt and skips the steps already done. Writes RUN/ (the training),
# RUN_surf/results, RUN_surf/eval.json and RUN_surf/breakdown_*.txt (benchmarks/error_breakdown.py's
# output for Pedestrian and Cyclist AP_BEV@0.5 and Car AP_3D@0.5); prints the commands' own
# output and, last, "done: RUN_surf/eval.json".
set -euo pipefail
if [ $# -lt 3 ]; then
  echo "usage: bash benchmarks/multiclass.sh TRAIN_DATA RUN SEED [--set KEY=VALUE ...]" >&2
  exit 2
fi
train_data=$1 run=$2 seed=$3
shift 3
eval_data=${EVAL_DATA:-data/kl2k}
split=$eval_data/ImageSets/val300.txt
[ -f "$split" ] || { echo "$split: missing (head -300 $eval_data/ImageSets/val.txt > $split)" >&2; exit 2; }
export OMP_NUM_THREADS=1
here=$(dirname "$0")

if [ ! -f "$run/final.pt" ]; then
  if [ -f "$run/last.pt" ]; then  # the run's saved config, exactly where it stopped
    tlnet train --data "$train_data" --split train --mode stereo --preset cpu --out "$run" --no-progress --resume
  else
    tlnet train --data "$train_data" --split train --mode stereo --preset cpu --out "$run" --no-progress \
      --set model.classes=Car,Pedestrian,Cyclist --set train.stage_iters=160,320,1200,160 \
      --set train.threads=1 --set train.seed="$seed" "$@"
  fi
fi
if [ ! -f "${run}_surf/eval.json" ]; then
  tlnet infer --checkpoint "$run/final.pt" --data "$eval_data" --split val300 --out "${run}_surf/results" \
    --no-progress --force --set model.stereo_align=true --set model.align.vote_iou=0
  tlnet eval --label-dir "$eval_data/training/label_2" --result-dir "${run}_surf/results" --split "$split" \
    --json "${run}_surf/eval.json"
fi
for spec in "Pedestrian bev" "Cyclist bev" "Car 3d"; do
  set -- $spec
  python "$here/error_breakdown.py" --data "$eval_data" --split val300 --results "${run}_surf/results" \
    --class "$1" --metric "$2" --iou 0.5 > "${run}_surf/breakdown_$1.txt"
done
echo "done: ${run}_surf/eval.json"
