#!/bin/bash
# The fourteenth session's candidates Q30 and Q60 (issue #12; docs/model-card.md, "Tried:
# the first head trained on cut crops"; the rule and its outcome:
# docs/eval/rule-cut-fourteenth-session.md).
#
#     bash docs/recipes/candidate-q-cut-heads.sh WORK_DIR
#
# J's recipe (docs/recipes/candidate-jkl-augmented-heads.sh) with a share of the crops cut by
# a random plane before their points are drawn (--cut 0.3 and 0.6: the image's edge or a
# nearer surface hiding part of the robot). It needs the crops and the first-stage /
# version-3-head files of candidate I's recipe (docs/recipes/candidate-i-heading-bins.sh).
# On this project's machine (2 vCPU, no GPU): 45 minutes, both side by side on one thread each.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C=$W/crops-h F=$W/v5-first-stage.pt V3=$W/v3-head-on-v5.pt
[ -f $F ] && [ -f $V3 ] || { echo "run docs/recipes/candidate-i-heading-bins.sh $W first"; exit 2; }
train_head() {  # NAME CUT
  robocal train-roi $C --checkpoint $F --out $W/run_$1 --groups 64 --heading-bins 12 \
    --points 512 --resample-points --mirror 0.5 --time-budget 45 --threads 1 --cut $2
  robocal export $W/run_$1/best.pt $W/$1-cascade.pt --then $V3
  robocal export $W/$1-cascade.pt $W/$1.pt --roi-heading-score 1
}
train_head q30 0.3 &
q30=$!
train_head q60 0.6
wait $q30  # a failure in the background run fails the recipe (a bare wait returns 0)
