#!/bin/bash
# A candidate that was measured and not shipped (issue #12, seventh session; docs/model-card.md,
# "Candidate C"): the first candidate's first stage (docs/recipes/candidate-composites-weighted.sh,
# its run3/last.pt) under a grouped head trained on crops of its own proposals, with version
# 3's head grafted on as the cascade's second. Only the first stage and the crops it proposes
# differ from version 4 (docs/recipes/husky_iiwa-v4.sh).
#
#     bash docs/recipes/candidate-c-heads-retrained.sh WORK_DIR
#
# WORK_DIR is the first candidate's (it holds data/, real/ and run3/). On this project's
# machine (2 vCPU, no GPU): cropping 11 minutes in two processes, the head 45 minutes (11,192
# iterations on two threads). Rerunning after a stop keeps the crops already written.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data R=$W/real C=$W/crops-c
F=$W/run3/last.pt
crops() { robocal crops "$@" --checkpoint $F --out $C --jitter-boxes 3 --any-yaw 0.3 --seed 4; }
crops $D/s2_a $D/s2_b $D/s2_neg $D/s1_neg &
crops $D/s2_c $D/s2_d
crops $R/train-composites/tum_fr1_xyz $R/train-composites/tum_fr1_plant \
  $R/train-negatives/tum_fr1_plant --passes 3
wait
crops $R/train-negatives/tum_fr1_xyz $R/train-negatives/hrt1 --passes 3 &
crops $R/train-composites2/tum_fr1_xyz $R/train-composites2/tum_fr1_plant --passes 3
wait
robocal train-roi $C --checkpoint $F --out $W/run_roi_c --groups 64 --time-budget 45 --threads 2
robocal export $F $W/v3-head-on-c.pt --heads-from model/weights/husky_iiwa-v3.pt
robocal export $W/run_roi_c/best.pt $W/candidate-c.pt --then $W/v3-head-on-c.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-c.pt \
  --names "candidate C (not shipped)" --json $W/candidate-c-heldout.json
