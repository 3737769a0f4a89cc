#!/bin/bash
# A candidate that was measured and not shipped (issue #12, sixth session; docs/model-card.md,
# "Tried: the first stage with the composites weighted up"): version 2's first stage (which
# is version 4's) trained further with the composites weighted up, under version 4's two
# heads. It found more composited robots and fired on more real robot-free frames.
#
#     bash docs/recipes/candidate-composites-weighted.sh WORK_DIR [REAL_DIR]
#
# WORK_DIR is v2's (docs/recipes/husky_iiwa-v2.sh WORK_DIR rendered its data and real
# folders; v4's recipe added real/train-composites2). What is new:
#   - two more draws of training composites (seeds 14002, 14003): four draws, 899 frames of
#     TUM fr1_xyz 0-99 and fr1_plant 0-25 with the robot on their floors, each twice: 18 % of
#     the 9,900 training frames (v2's stage 2: 675 of 16,900, 4 %);
#   - the real training negatives three times each, the plant's six times;
#   - s2_a..d, s2_neg, s1_a, s1_neg once each; no mining;
#   - validation loss (best.pt, not shipped) on s3_val (seed 12001) and composites of the
#     training frames drawn with seed 12002;
#   - version 4's heads grafted on unchanged (export --heads-from): they crop the whole
#     cloud around the boxes they are given and never read the first stage's features.
# On this project's machine (2 vCPU, no GPU): the composites about 2 minutes, training 65
# minutes. Rerunning after a stop resumes the run.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
REAL=${2:-../shared/real}
D=$W/data R=$W/real M=$W/mix-v5
L=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
# s3_val: version 4's selection set (docs/model-card.md, "Version 4", "Selection")
[ -f $D/s3_val/meta.json ] || robocal synth --out $D/s3_val --frames 300 --seed 12001 \
  --arm random --lut $L --lens-jitter-deg 1 --decoys 0.5 --workers 2
comp() { [ -d "$2" ] || robocal composite --real "$REAL" --out "$2" --split train \
  --kind composites --per-frame "$3" --seed "$1"; }
comp 14002 $R/train-composites3 5
comp 14003 $R/train-composites4 5
comp 12002 $W/val-composites 2
mk() { [ -d "$M/$1" ] || robocal mix "${@:2}" --out "$M/$1" > /dev/null; }
N=$R/train-negatives
mk neg_xyz $N/tum_fr1_xyz $N/tum_fr1_xyz $N/tum_fr1_xyz
mk neg_hrt1 $N/hrt1 $N/hrt1 $N/hrt1
mk neg_plant $N/tum_fr1_plant $N/tum_fr1_plant $N/tum_fr1_plant $N/tum_fr1_plant \
  $N/tum_fr1_plant $N/tum_fr1_plant
for f in tum_fr1_xyz tum_fr1_plant; do
  mk comp_$f $R/train-composites/$f $R/train-composites2/$f $R/train-composites3/$f \
    $R/train-composites4/$f --robot-repeats 2
done
resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
robocal train --data $D/s2_a --data $D/s2_b --data $D/s2_c --data $D/s2_d --data $D/s2_neg \
  --data $D/s1_a --data $D/s1_neg --data $M/neg_xyz --data $M/neg_hrt1 --data $M/neg_plant \
  --data $M/comp_tum_fr1_xyz --data $M/comp_tum_fr1_plant \
  --val $D/s3_val --val $W/val-composites/tum_fr1_xyz --val $W/val-composites/tum_fr1_plant \
  --out $W/run3 --config cpu --init model/weights/husky_iiwa-v2.pt --lr 3e-4 \
  --time-budget 65 $(resume $W/run3)
robocal export $W/run3/last.pt $W/candidate.pt --heads-from model/weights/husky_iiwa.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate.pt \
  --names candidate --json $W/candidate-heldout.json
