#!/bin/bash
# The seventeenth session's candidates (issue #12; docs/model-card.md, "Tried: the heads
# trained on four more composite draws"; the rule and its outcome:
# docs/eval/rule-composite-draws-seventeenth-session.md).
#
#     bash docs/recipes/candidate-u-composite-draws.sh WORK_DIR
#
# Four more composite draws of the training split's real frames (the 45 with a floor, eight
# placements each, seeds 17110-17113), cropped as candidate H's composites, and two heads
# trained on candidate H's crops, the look-down crops and these: a second head U of version
# 3's shape (head T's recipe) and a first head FU (candidate R's recipe). Candidate I's
# recipe (docs/recipes/candidate-i-heading-bins.sh: crops-h, v5-first-stage.pt, run_bins),
# candidate R's (docs/recipes/candidate-r-look-down-heads.sh: crops-ld, run_r) and candidate
# T's (docs/recipes/candidate-t-second-heads.sh: run_t) must have run in WORK_DIR. On this
# project's machine (2 vCPU, no GPU): the composites about 5 minutes, cropping about 4, the
# two heads 40 minutes side by side on one thread each. Run it with the project's virtual
# environment active (robocal, python).
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C="$W/crops-h" CL="$W/crops-ld" F="$W/v5-first-stage.pt" R="$W/run_r/best.pt" I="$W/run_bins/best.pt"
T="$W/run_t/best.pt" CW="$W/crops-cw" RC="$W/real-cw"
for p in "$C" "$CL" "$F" "$R" "$I" "$T"; do
  [ -e "$p" ] || { echo "missing $p: run the recipes of candidates I, R and T in $W first"; exit 2; }
done
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT  # a failed step stops its background twin

composites() {  # NAME SEED: one composite draw of the training frames (not a held-out draw)
  [ -d "$RC/comp-$1" ] || robocal composite --out "$RC/comp-$1" --split train --kind composites \
    --per-frame 8 --seed "$2"; }
composites c 17110 & a=$!; composites d 17111; wait $a
composites e 17112 & a=$!; composites f 17113; wait $a

# Version 5's proposals and three jittered true boxes per robot (30 % with any heading),
# 2,048 points, three passes: as candidate H's composites (there seed 5).
# The first two draws' crops go to crops-cw/a and the last two's to crops-cw/b, so that V2
# (below) can take the first two alone. The seventeenth session wrote all eight files to one
# folder (/tmp/v17/crops-cw, the composites under /tmp/v17/real): the crops do not depend on
# the folder, but each dataset's draws are seeded by its path, so another WORK_DIR gives
# other jitter.
crops() { local out=$1; shift; OMP_NUM_THREADS=1 robocal crops "$@" --checkpoint model/weights/husky_iiwa-v5.pt \
  --out "$out" --jitter-boxes 3 --any-yaw 0.3 --seed 7 --points 2048 --passes 3; }
crops "$CW/a" "$RC"/comp-c/tum_fr1_{xyz,plant} "$RC"/comp-d/tum_fr1_{xyz,plant} & a=$!
crops "$CW/b" "$RC"/comp-e/tum_fr1_{xyz,plant} "$RC"/comp-f/tum_fr1_{xyz,plant}
wait $a

train_head() {  # NAME MINUTES CROPS... -- FLAGS...: one head on the frozen first stage, one thread
  local name=$1 minutes=$2; shift 2
  local crops=(); while [ "$1" != -- ]; do crops+=("$1"); shift; done; shift
  robocal train-roi "${crops[@]}" --checkpoint "$F" --out "$W/run_$name" --points 512 \
    --resample-points --mirror 0.5 --time-budget "$minutes" --threads 1 "$@"
}
cascade() { robocal export "$1" "$W/$2.pt" --then "$3" --roi-heading-score 1; }  # FIRST NAME SECOND

train_head u 40 "$C" "$CL" "$CW/a" "$CW/b" -- --groups 0 & a=$!
train_head fu 40 "$C" "$CL" "$CW/a" "$CW/b" -- --groups 64 --heading-bins 12
wait $a  # a failure in the background run fails the recipe (a bare wait returns 0)

# The four cascades of the rule.
cascade "$I" 7U "$W/run_u/best.pt"
cascade "$R" RU "$W/run_u/best.pt"
cascade "$W/run_fu/best.pt" FT "$T"
cascade "$W/run_fu/best.pt" FU "$W/run_u/best.pt"

# The next second heads (docs/eval/rule-second-head-yaw-seventeenth-session.md): U's yaw
# was worse, so V classifies its heading correction into 12 bins (as FU's first head does),
# and V2 trains on only the first two of the four new composite draws. 35 minutes each on
# one thread, side by side; each goes after FU's first head.
train_head v 35 "$C" "$CL" "$CW/a" "$CW/b" -- --groups 0 --heading-bins 12 & a=$!
train_head v2 35 "$C" "$CL" "$CW/a" -- --groups 0
wait $a
cascade "$W/run_fu/best.pt" FV "$W/run_v/best.pt"
cascade "$W/run_fu/best.pt" FV2 "$W/run_v2/best.pt"
