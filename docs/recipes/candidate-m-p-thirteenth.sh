#!/bin/bash
# The thirteenth session's candidates (issue #12; docs/model-card.md, "Tried: test-time views
# of the first head, and the robot's model for the heading"; the rule and its outcomes:
# docs/eval/rule-tta-thirteenth-session.md). Neither shipped.
#
#     bash docs/recipes/candidate-m-p-thirteenth.sh WORK_DIR
#
# It needs candidate J (docs/recipes/candidate-jkl-augmented-heads.sh: WORK_DIR/j.pt), the
# crops and the first-stage / version-3-head files of candidate I's recipe, and candidate
# I's recipe's draw function for the held-out draws. On this project's machine (2 vCPU, no
# GPU): P15 and P30 45 minutes side by side on one thread each.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C=$W/crops-h F=$W/v5-first-stage.pt V3=$W/v3-head-on-v5.pt
[ -f $W/j.pt ] || { echo "run docs/recipes/candidate-jkl-augmented-heads.sh $W first"; exit 2; }

# M: J's weights, its first head judging 2 draws of each crop's points and their mirrors.
robocal export $W/j.pt $W/m.pt --roi-draws 2 --roi-mirror

# P15, P30: J's recipe with the points within 0.15 / 0.30 m of the floor left out of the
# first head's crops; each also with 2 draws mirrored (-v).
train_head() {  # NAME CUT
  robocal train-roi $C --checkpoint $F --out $W/run_$1 --groups 64 --heading-bins 12 \
    --points 512 --resample-points --mirror 0.5 --time-budget 45 --threads 1 --floor-cut $2
  robocal export $W/run_$1/best.pt $W/$1-cascade.pt --then $V3
  robocal export $W/$1-cascade.pt $W/$1.pt --roi-heading-score 1
  robocal export $W/$1.pt $W/$1-v.pt --roi-draws 2 --roi-mirror
}
train_head p15 0.15 &
p15=$!
train_head p30 0.30
wait $p15  # a failure in the background run fails the recipe (a bare wait returns 0)

# Selection on the training-split sets (composites seed 17200, synthetic 17201; candidate
# I's recipe makes them): AP@0.5 and flips of each (robocal.model.evaluate.compute_metrics).
# M was judged against version 7 on an eighth held-out draw:
#     draw $W/draw8 985
#     judge docs/eval/heldout-sets-eighth-draw.json eighth 985 model/weights/husky_iiwa.pt \
#       $W/m.pt v7 M $W/cmp-eighth
# No P was eligible; the ninth and tenth draws (draw $W/draw9 986; draw $W/draw10 987;
# docs/eval/heldout-sets-ninth-tenth-draws.json) were rendered for them and stay unread.
