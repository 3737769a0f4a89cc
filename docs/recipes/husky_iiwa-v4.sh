#!/bin/bash
# How model/weights/husky_iiwa.pt (v4, issue #12) was made from v2: a new second stage.
#
#     bash docs/recipes/husky_iiwa-v4.sh WORK_DIR [REAL_DIR]
#
# WORK_DIR is v2's (docs/recipes/husky_iiwa-v2.sh WORK_DIR rendered its data: this script
# needs its data/ and real/ folders, not its runs). The first stage is v2's network, frozen
# (model/weights/husky_iiwa-v2.pt), as in v3; what changes is the head and its crops:
#   - crops of v3's sets (s2_a..d, s2_neg, s1_neg, the real training negatives) and of two
#     draws of training composites (seeds 14000 and 14001); three augmented passes of each
#     real set (v3: four of one draw); s1_a..d left out, as in v3;
#   - three jittered true boxes per robot (v3: two), 30 % of them with any heading
#     (--any-yaw 0.3; v3: none);
#   - the grouped head (--groups 64: local features in the crop);
#   - a cascade: that head, then version 3's (export --then model/weights/husky_iiwa-v3.pt),
#     the score the first stage's times both heads' probabilities.
# On this project's machine (2 vCPU, no GPU): the second composites 1.5 minutes, cropping
# about 15 minutes in two processes, the head 45 minutes (8,078 iterations). Rerunning after a stop keeps the
# crops already written (and refuses ones made with other settings).
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
REAL=${2:-../shared/real}
D=$W/data R=$W/real C=$W/crops-v4
V2=model/weights/husky_iiwa-v2.pt
[ -d $R/train-composites2 ] || robocal composite --real "$REAL" --out $R/train-composites2 \
  --split train --kind composites --per-frame 5 --seed 14001
crops() { robocal crops "$@" --checkpoint $V2 --out $C --jitter-boxes 3 --any-yaw 0.3 --seed 4; }
crops $D/s2_a $D/s2_b $D/s2_neg $D/s1_neg &
crops $D/s2_c $D/s2_d
crops $R/train-composites/tum_fr1_xyz $R/train-composites/tum_fr1_plant \
  $R/train-negatives/tum_fr1_plant --passes 3
wait
crops $R/train-negatives/tum_fr1_xyz $R/train-negatives/hrt1 --passes 3 &
crops $R/train-composites2/tum_fr1_xyz $R/train-composites2/tum_fr1_plant --passes 3
wait
# One thread: it trained beside the plain head it was compared with (docs/model-card.md).
robocal train-roi $C --checkpoint $V2 --out $W/run_roi_v4 --groups 64 --time-budget 45 --threads 1
robocal export $W/run_roi_v4/best.pt model/weights/husky_iiwa.pt --then model/weights/husky_iiwa-v3.pt
