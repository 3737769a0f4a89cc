#!/bin/bash
# How model/weights/husky_iiwa.pt (v5, issue #12, seventh session; docs/model-card.md, "Version 5") was made:
# version 2's first stage (version 4's) fine-tuned with synthetic frames most of whose
# sequences aim off the robot (robocal synth --partial / --partial-aim), so that many robots
# show in part, under version 4's two heads (export --heads-from).
#
#     bash docs/recipes/candidate-d-partial-views.sh WORK_DIR
#
# WORK_DIR is the first candidate's (docs/recipes/candidate-composites-weighted.sh: data/,
# real/, mix-v5/ with its real-negative mixes). What differs from that candidate: the
# composites back at version 2's weight (one draw, seed 14000, each robot three times) and
# 1,600 frames of partial views. On this project's machine (2 vCPU, no GPU): rendering 7
# minutes, training 55 minutes. Rerunning after a stop resumes the run.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data R=$W/real M=$W/mix-v5 MD=$W/mix-d
L=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
P="--arm random --lut $L --lens-jitter-deg 1 --decoys 0.3 --partial 0.8 --partial-aim 1.2 --distance 0.8 3.5 --workers 2"
[ -f $D/s4_part/meta.json ] || robocal synth --out $D/s4_part --frames 1600 --seed 15010 $P
[ -f $D/s4_part_val/meta.json ] || robocal synth --out $D/s4_part_val --frames 300 --seed 15011 $P
for f in tum_fr1_xyz tum_fr1_plant; do
  [ -d $MD/comp_$f ] || robocal mix $R/train-composites/$f --robot-repeats 3 --out $MD/comp_$f > /dev/null
done
resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
robocal train --data $D/s2_a --data $D/s2_b --data $D/s2_c --data $D/s2_d --data $D/s2_neg \
  --data $D/s1_a --data $D/s1_neg --data $M/neg_xyz --data $M/neg_hrt1 --data $M/neg_plant \
  --data $MD/comp_tum_fr1_xyz --data $MD/comp_tum_fr1_plant --data $D/s4_part \
  --val $D/s3_val --val $D/s4_part_val --val $W/val-composites/tum_fr1_xyz \
  --val $W/val-composites/tum_fr1_plant \
  --out $W/run-d --config cpu --init model/weights/husky_iiwa-v2.pt --lr 3e-4 \
  --time-budget 55 $(resume $W/run-d)
# best.pt (lowest validation loss; here the last); version 4 is model/weights/husky_iiwa-v4.pt
robocal export $W/run-d/best.pt model/weights/husky_iiwa.pt --heads-from model/weights/husky_iiwa-v4.pt
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint model/weights/husky_iiwa.pt \
  --names v5 --json $W/v5-heldout.json
