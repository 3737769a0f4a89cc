#!/bin/bash
# Candidate E (issue #12, eighth session; docs/model-card.md, "Tried: version 5's first stage
# trained longer"; not shipped): version 5's first stage (candidate D's run-d/best.pt) trained
# a further 60 minutes on D's data and validation sets, the same step schedule (lr 3e-4, /10
# at 70 % and 90 % of the budget), best.pt by validation loss, version 4's heads grafted on.
#
#     bash docs/recipes/candidate-e-longer.sh WORK_DIR
#
# WORK_DIR is version 5's (docs/recipes/husky_iiwa-v5.sh: data/, mix-v5/, mix-d/, val-composites/
# and run-d/). On this project's machine (2 vCPU, no GPU): 60 minutes of training (2,947
# iterations), best validation loss 14.597 (D's 14.646). Rerunning after a stop resumes.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data M=$W/mix-v5 MD=$W/mix-d
resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
robocal train --data $D/s2_a --data $D/s2_b --data $D/s2_c --data $D/s2_d --data $D/s2_neg \
  --data $D/s1_a --data $D/s1_neg --data $M/neg_xyz --data $M/neg_hrt1 --data $M/neg_plant \
  --data $MD/comp_tum_fr1_xyz --data $MD/comp_tum_fr1_plant --data $D/s4_part \
  --val $D/s3_val --val $D/s4_part_val --val $W/val-composites/tum_fr1_xyz \
  --val $W/val-composites/tum_fr1_plant \
  --out $W/run-e --config cpu --init $W/run-d/best.pt --lr 3e-4 \
  --time-budget 60 $(resume $W/run-e)
robocal export $W/run-e/best.pt $W/candidate-e.pt --heads-from model/weights/husky_iiwa-v4.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-e.pt \
  --names E --json $W/candidate-e-heldout.json
