#!/bin/bash
# The sixteenth session's candidates, of which 7T shipped as version 8 (issue #12;
# docs/model-card.md, "Version 8: a second head trained on views that look down"; the rule
# and its outcome: docs/eval/rule-second-head-sixteenth-session.md).
#
#     bash docs/recipes/candidate-t-second-heads.sh WORK_DIR
#
# A new second head of version 3's shape (a plain PointNet on 512 points, direct heading)
# trained on candidate H's crops plus the look-down crops of candidate R's recipe. Both
# candidate I's recipe (docs/recipes/candidate-i-heading-bins.sh: crops-h, v5-first-stage.pt,
# run_bins) and candidate R's (docs/recipes/candidate-r-look-down-heads.sh: crops-ld, run_r)
# must have run in WORK_DIR. Head T counts the look-down crops once, head
# T2 twice. Each goes after R's first head and after version 7's (candidate I's run_bins,
# docs/recipes/candidate-i-heading-bins.sh), with heading score 1: four cascades. On this
# project's machine (2 vCPU, no GPU): the two heads 40 minutes side by side on one thread
# each (about 4 iterations a second each). Run it with the project's virtual environment
# active (robocal, python).
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C="$W/crops-h" CL="$W/crops-ld" F="$W/v5-first-stage.pt" R="$W/run_r/best.pt" I="$W/run_bins/best.pt"
for p in "$C" "$CL" "$F" "$R" "$I"; do
  [ -e "$p" ] || { echo "missing $p: run the recipes of candidates I and R in $W first"; exit 2; }
done
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT  # a failed step stops its background twin

second_head() {  # NAME CROPS...
  local name=$1; shift
  robocal train-roi "$@" --checkpoint "$F" --out "$W/run_$name" --groups 0 --points 512 \
    --resample-points --mirror 0.5 --time-budget 40 --threads 1
}
second_head t "$C" "$CL" &
t=$!
second_head t2 "$C" "$CL" "$CL"  # the look-down crops counted twice (their validation crops too)
wait $t  # a failure in the background run fails the recipe (a bare wait returns 0)

for h in t t2; do
  for first in "R:$R" "7:$I"; do
    tag=${first%%:*}${h^^}
    robocal export "${first#*:}" "$W/$tag.pt" --then "$W/run_$h/best.pt" --roi-heading-score 1
  done
done

# 7T was selected on the training-split sets and judged against version 7 on the ninth and
# tenth held-out draws (docs/eval/heldout-sets-ninth-tenth-draws.json; the commands are in
# docs/model-card.md, "Reproduce"); it ships as model/weights/husky_iiwa.pt (version 8).
# After that, two more draws were rendered for the next candidate and left unread, with the
# draw function of docs/recipes/candidate-i-heading-bins.sh:
#     draw $W/draw11 988; draw $W/draw12 989   # docs/eval/heldout-sets-eleventh-twelfth-draws.json
