#!/bin/bash
# Candidate B, measured and not shipped (issue #12, sixth session; docs/model-card.md, "Tried:
# the first stage with the composites weighted up", "Candidate B"): the first candidate's
# recipe on the train-fit real frames only, composites once, validated on train-val.
#
#     bash docs/recipes/candidate-b-train-fit.sh WORK_DIR [REAL_DIR]
#
# WORK_DIR is v2's (its data/ folder, and data/s3_val from candidate-composites-weighted.sh).
# On this project's machine (2 vCPU, no GPU): the composites about 4 minutes (four processes),
# training 40 minutes (1,736 iterations).
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
REAL=${2:-../shared/real}
D=$W/data R=$W/real-b M=$W/mix-b
real() { [ -d "$R/$1" ] || robocal composite --real "$REAL" --out "$R/$1" "${@:2}"; }
real train-fit-negatives --split train-fit --kind negatives
real train-val-negatives --split train-val --kind negatives
real train-val-composites --split train-val --kind composites --per-frame 5 --seed 12003
for s in 14010 14011 14012 14013; do
  real train-fit-composites-$s --split train-fit --kind composites --per-frame 5 --seed $s
done
mk() { [ -d "$M/$1" ] || robocal mix "${@:2}" --out "$M/$1" > /dev/null; }
N=$R/train-fit-negatives
mk neg_xyz $N/tum_fr1_xyz $N/tum_fr1_xyz $N/tum_fr1_xyz
mk neg_hrt1 $N/hrt1 $N/hrt1 $N/hrt1
mk neg_plant $N/tum_fr1_plant $N/tum_fr1_plant $N/tum_fr1_plant $N/tum_fr1_plant \
  $N/tum_fr1_plant $N/tum_fr1_plant
for f in tum_fr1_xyz tum_fr1_plant; do
  mk comp_$f $R/train-fit-composites-1401{0,1,2,3}/$f
done
V=$R/train-val-negatives C=$R/train-val-composites
resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
robocal train --data $D/s2_a --data $D/s2_b --data $D/s2_c --data $D/s2_d --data $D/s2_neg \
  --data $D/s1_a --data $D/s1_neg --data $M/neg_xyz --data $M/neg_hrt1 --data $M/neg_plant \
  --data $M/comp_tum_fr1_xyz --data $M/comp_tum_fr1_plant \
  --val $D/s3_val --val $C/tum_fr1_xyz --val $C/tum_fr1_plant \
  --val $V/tum_fr1_xyz --val $V/tum_fr1_plant --val $V/hrt1 \
  --out $W/run-b --config cpu --init model/weights/husky_iiwa-v2.pt --lr 3e-4 \
  --time-budget 40 $(resume $W/run-b)
robocal export $W/run-b/last.pt $W/candidate-b.pt --heads-from model/weights/husky_iiwa.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-b.pt \
  --names "candidate B" --json $W/candidate-b-heldout.json
