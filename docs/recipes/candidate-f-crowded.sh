#!/bin/bash
# Candidate F (issue #12, ninth session; docs/model-card.md, "Tried: the robot among things";
# not shipped): candidate E's recipe (docs/recipes/candidate-e-longer.sh) with one training
# set more, c_crowd (the robot among things, synth --crowded), and the crowded pair's set as
# one more validation set. E is its control.
#
#     bash docs/recipes/candidate-f-crowded.sh WORK_DIR
#
# WORK_DIR is version 5's (docs/recipes/husky_iiwa-v5.sh: data/, mix-v5/, mix-d/,
# val-composites/ and run-d/). On this project's machine (2 vCPU, no GPU): rendering 215 s
# (two workers) and 43 s, then 60 minutes of training (3,315 iterations), best validation
# loss 14.991. Rerunning after a stop resumes.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data M=$W/mix-v5 MD=$W/mix-d LUT=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
[ -d $D/c_crowd ] || robocal synth --out $D/c_crowd --frames 2000 --seed 16010 --crowded 0.8 \
  --arm random --lut $LUT --lens-jitter-deg 1 --decoys 0.3 --partial 0.3 --partial-aim 1.0 --workers 2
[ -d $D/c_crowd_val ] || robocal synth --out $D/c_crowd_val --frames 200 --seed 16100 --crowded 1 \
  --arm random --lut $LUT --lens-jitter-deg 1 --decoys 0.5
resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
robocal train --data $D/s2_a --data $D/s2_b --data $D/s2_c --data $D/s2_d --data $D/s2_neg \
  --data $D/s1_a --data $D/s1_neg --data $M/neg_xyz --data $M/neg_hrt1 --data $M/neg_plant \
  --data $MD/comp_tum_fr1_xyz --data $MD/comp_tum_fr1_plant --data $D/s4_part --data $D/c_crowd \
  --val $D/s3_val --val $D/s4_part_val --val $W/val-composites/tum_fr1_xyz \
  --val $W/val-composites/tum_fr1_plant --val $D/c_crowd_val \
  --out $W/run-f --config cpu --init $W/run-d/best.pt --lr 3e-4 \
  --time-budget 60 $(resume $W/run-f)
robocal export $W/run-f/best.pt $W/candidate-f.pt --heads-from model/weights/husky_iiwa-v4.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-f.pt \
  --names "candidate F (crowded)" --json $W/candidate-f-heldout.json
