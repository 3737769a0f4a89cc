#!/bin/bash
# How model/weights/husky_iiwa.pt (v3, issue #12) was made from v2: the second stage.
#
#     bash docs/recipes/husky_iiwa-v3.sh WORK_DIR
#
# WORK_DIR is v2's (docs/recipes/husky_iiwa-v2.sh WORK_DIR made its data); the first stage is
# v2's network, frozen (model/weights/husky_iiwa-v2.pt), so only the crops are new. On this
# project's machine (2 vCPU, no GPU): cropping about 40 minutes (two processes), training the
# head 30 minutes. Rerunning after a stop keeps the crops files already written.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data R=$W/real C=$W/crops
V2=model/weights/husky_iiwa-v2.pt
# Real frames (small sets) four augmented passes each, synthetic ones one; two processes.
robocal crops $R/train-negatives/tum_fr1_xyz $R/train-negatives/tum_fr1_plant \
  $R/train-negatives/hrt1 $R/train-composites/tum_fr1_xyz $R/train-composites/tum_fr1_plant \
  --passes 4 --checkpoint $V2 --out $C &
robocal crops $D/s2_neg $D/s2_a $D/s2_b $D/s2_c $D/s2_d --checkpoint $V2 --out $C
wait
robocal crops $D/s1_neg --checkpoint $V2 --out $C  # (here: in the first process, after the real frames)
robocal train-roi $C --checkpoint $V2 --out $W/run_roi --time-budget 30
robocal export $W/run_roi/best.pt model/weights/husky_iiwa.pt
