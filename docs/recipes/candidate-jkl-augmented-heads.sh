#!/bin/bash
# Candidates J, K and L (issue #12, twelfth session; docs/model-card.md, "Twelfth session"):
# version 6's first head retrained with its crops augmented. Version 6's head overfits its
# crops (end of training: train loss 2.45, heading 0.84; validation 3.48, heading 1.35):
# its 512 points were the first 512 of each 2,048-point crop, the same every epoch, and
# no crop was mirrored.
#   J: each step draws the 512 points at random among the crop's 2,048
#      (--resample-points) and mirrors half the crops left to right (--mirror 0.5);
#   K: J with 1,024 points;
#   L: J with the floor's points left out of the crops (--floor-cut 0.05: 55 % of a
#      robot's crop points lie within 3 cm of the floor).
# Each is version 5's first stage, frozen, under the new 64-group, 12-bin head, then
# version 3's head second, with the heading certainty in the score (as version 7).
#
#     bash docs/recipes/candidate-jkl-augmented-heads.sh WORK_DIR
#
# It reuses candidate H's crops (docs/recipes/candidate-h-dense-heads.sh) and the first
# stage and version-3 head files candidate I's recipe writes. On this project's machine
# (2 vCPU, no GPU): J and K 45 minutes side by side on one thread each, then L 45 minutes
# on one thread while the selection runs on the other.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C=$W/crops-h F=$W/v5-first-stage.pt V3=$W/v3-head-on-v5.pt V7=model/weights/husky_iiwa.pt  # version 7, shipped
[ -f $F ] && [ -f $V3 ] || { echo "run docs/recipes/candidate-i-heading-bins.sh $W first"; exit 2; }
train_head() {  # NAME POINTS EXTRA...
  local n=$1 k=$2
  shift 2
  robocal train-roi $C --checkpoint $F --out $W/run_$n --groups 64 --heading-bins 12 \
    --points $k --resample-points --mirror 0.5 --time-budget 45 --threads 1 "$@"
  robocal export $W/run_$n/best.pt $W/$n-cascade.pt --then $V3
  robocal export $W/$n-cascade.pt $W/$n.pt --roi-heading-score 1
}
train_head j 512 &
train_head k 1024
wait
train_head l 512 --floor-cut 0.05

# Selection on training-split sets only (composites of the training split's real frames,
# seed 17200, and synthetic frames, seed 17201; see candidate I's recipe), each with
# roi_turns 1 and 2 (robocal export X.pt X2.pt --roi-turns 2). Selected: L with 2 turns.
# It was judged against version 7 on a fifth held-out draw and J on a sixth
# (docs/eval/heldout-sets-fifth-draw.json, -sixth-draw.json), with candidate I's recipe's
# draw and judge functions (source them, or copy them here):
#     robocal export $W/l.pt $W/l2.pt --roi-turns 2
#     draw $W/draw5 983
#     judge docs/eval/heldout-sets-fifth-draw.json fifth 983 $V7 $W/l2.pt v7 L2 $W/cmp-fifth
#     draw $W/draw6 984
#     judge docs/eval/heldout-sets-sixth-draw.json sixth 984 $V7 $W/j.pt v7 J $W/cmp-sixth
# Flips per set: robocal.model.evaluate.compute_metrics over the same frames.
