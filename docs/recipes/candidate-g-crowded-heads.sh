#!/bin/bash
# Candidate G (issue #12, ninth session; docs/model-card.md, "Tried: the robot among things";
# not shipped): candidate F's first stage (docs/recipes/candidate-f-crowded.sh) with a new
# grouped first head, version 4's head recipe on crops of F's first stage plus crops of
# c_crowd, and version 3's head second, as in version 4.
#
#     bash docs/recipes/candidate-g-crowded-heads.sh WORK_DIR
#
# WORK_DIR is candidate F's (data/ with c_crowd, real/ as version 4's recipe makes it, run-f/).
# On this project's machine (2 vCPU, no GPU): cropping 12 minutes in two processes (beside a
# held-out run), the head 30 minutes (9,429 iterations). A rerun keeps the crops written.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data R=$W/real C=$W/crops-g F=$W/run-f/best.pt
crops() { robocal crops "$@" --checkpoint $F --out $C --jitter-boxes 3 --any-yaw 0.3 --seed 4; }
crops $D/s2_a $D/s2_b $D/s2_neg $D/s1_neg $D/c_crowd &
crops $D/s2_c $D/s2_d
crops $R/train-composites/tum_fr1_xyz $R/train-composites/tum_fr1_plant \
  $R/train-negatives/tum_fr1_plant --passes 3
wait
crops $R/train-negatives/tum_fr1_xyz $R/train-negatives/hrt1 --passes 3 &
crops $R/train-composites2/tum_fr1_xyz $R/train-composites2/tum_fr1_plant --passes 3
wait
robocal train-roi $C --checkpoint $F --out $W/run_roi_g --groups 64 --time-budget 30 --threads 2
robocal export $F $W/v3-head-on-f.pt --heads-from model/weights/husky_iiwa-v3.pt
robocal export $W/run_roi_g/best.pt $W/candidate-g.pt --then $W/v3-head-on-f.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-g.pt \
  --names "candidate G (crowded, heads)" --json $W/candidate-g-heldout.json
