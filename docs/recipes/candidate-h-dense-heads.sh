#!/bin/bash
# Candidate H (issue #12, tenth session; docs/model-card.md, "Denser crops for the heads"):
# version 5's first stage, frozen and unchanged, under a new first head trained on crops of
# 2048 points (versions 3 to 5: 512), then version 3's head on its own 512-point crops.
#
#     bash docs/recipes/candidate-h-dense-heads.sh WORK_DIR
#
# On this project's machine (2 vCPU, no GPU): rendering about 15 minutes, cropping about
# 15 minutes, the two heads 30 minutes side by side on one thread each. A rerun skips what
# is written (the crops of a dataset are kept once written).
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
D=$W/data R=$W/real C=$W/crops-h V5=model/weights/husky_iiwa-v5.pt  # version 5 (shipped as husky_iiwa.pt until version 6)
L=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
mkdir -p "$D" "$R"
s() { [ -f "$1/meta.json" ] || robocal synth --out "$@" --workers 2; }

# Data: new seeds (17000-17101), nothing shared with the held-out sets. The robot frames
# show it in part more often than synth's default (--partial 0.4; t_c 0.8, aimed 1.2 m off)
# and among things (--crowded 0.3); the composites are two new draws of the training
# split's real frames, eight placements each.
[ -d $R/train-negatives ] || robocal composite --out $R/train-negatives --split train --kind negatives
[ -d $R/comp-a ] || robocal composite --out $R/comp-a --split train --kind composites --per-frame 8 --seed 17100
[ -d $R/comp-b ] || robocal composite --out $R/comp-b --split train --kind composites --per-frame 8 --seed 17101
s $D/t_a --frames 1200 --seed 17000 --arm random --lut $L --lens-jitter-deg 1 --decoys 0.4 --partial 0.4 --crowded 0.3
s $D/t_b --frames 800 --seed 17001 --arm random --lens-jitter-deg 1 --decoys 0.4 --partial 0.4 --crowded 0.3
s $D/t_c --frames 600 --seed 17003 --arm random --lut $L --partial 0.8 --partial-aim 1.2 --distance 0.8 3.5
s $D/t_neg --frames 800 --seed 17002 --arm random --lut $L --lens-jitter-deg 1 --robot-absent 1 --decoys 0.7

# Crops of version 5's first-stage proposals and of jittered true boxes (version 4's jitter:
# three per robot, 30 % with any heading), 2048 points each.
crops() { robocal crops "$@" --checkpoint $V5 --out $C --jitter-boxes 3 --any-yaw 0.3 --seed 5 --points 2048; }
crops $D/t_a $D/t_neg &
crops $D/t_b $D/t_c
wait
crops $R/comp-a/tum_fr1_xyz $R/comp-a/tum_fr1_plant $R/train-negatives/tum_fr1_plant --passes 3 &
crops $R/comp-b/tum_fr1_xyz $R/comp-b/tum_fr1_plant $R/train-negatives/tum_fr1_xyz $R/train-negatives/hrt1 --passes 3
wait

# Two first heads side by side, one thread each, both grouped (a plain PointNet on 2048
# points ran at 0.6 iterations a second on one thread, a fifth of the grouped head's speed,
# and was stopped after 150); the one with the lower validation loss (the crops' every 20th
# frame) goes first in the cascade: 128 groups (1.700 after 2,767 iterations) against 64
# (1.724 after 5,803).
robocal export $V5 $W/v5-first-stage.pt --no-heads  # what a new head trains on
robocal train-roi $C --checkpoint $W/v5-first-stage.pt --out $W/run_h_g64 --groups 64 --time-budget 30 --threads 1 &
robocal train-roi $C --checkpoint $W/v5-first-stage.pt --out $W/run_h_g128 --groups 128 --time-budget 30 --threads 1
wait

# Version 3's head on version 5's first stage, second, drawing its own 512 points.
robocal export $W/v5-first-stage.pt $W/v3-head-on-v5.pt --heads-from model/weights/husky_iiwa-v3.pt
robocal export $W/run_h_g128/best.pt $W/candidate-h.pt --then $W/v3-head-on-v5.pt

# Judged: both held-out draws, and the paired bootstrap against version 5. The fresh draw is
# the held-out one (docs/model-card.md, "Held-out sets") with seeds 9801-9805; the sets files
# name the directories as they were here (/tmp/v10/fresh, /tmp/v10/comp10; the first draw
# /tmp/v2/heldout and /tmp/ds).
F=$W/fresh
robocal composite --out $F/composites --split heldout --kind composites --per-frame 3 --seed 9805
s $F/r_real --frames 200 --seed 9801 --arm random --lut $L
s $F/r_jit1 --frames 200 --seed 9802 --arm random --lut $L --lens-jitter-deg 1
s $F/r_jit2 --frames 200 --seed 9803 --arm random --lens-jitter-deg 1
s $F/r_nom --frames 100 --seed 9804 --arm random
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-h.pt \
  --names "candidate H" --json $W/candidate-h-heldout.json
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets-fresh.json --checkpoint $W/candidate-h.pt \
  --names "candidate H" --json $W/candidate-h-fresh.json
python benchmarks/compare_ap.py --sets docs/eval/heldout-sets-two-draws.json \
  --set "randomised held-out: synth-3, 4 lenses (seeds 9701-9704)" \
  --set "composited real backgrounds (held-out frames, seed 9705)" \
  --set "randomised held-out, fresh draw: synth-3, 4 lenses (seeds 9801-9804)" \
  --set "composited real backgrounds, fresh draw (held-out frames, seed 9805)" \
  --checkpoint $V5 --checkpoint $W/candidate-h.pt --names v5 H --cache $W/frames \
  --json $W/compare-both-draws.json
# A third draw of the held-out composites, 10 placements per frame (590 robots), made after
# the two above had been read: H - v5 -0.036 [-0.062, -0.010] (by scene).
robocal composite --out $W/comp10 --split heldout --kind composites --per-frame 10 --seed 9905
python benchmarks/compare_ap.py --sets docs/eval/heldout-sets-fresh.json \
  --set "composited real backgrounds, 10 placements per held-out frame (seed 9905)" \
  --checkpoint $V5 --checkpoint $W/candidate-h.pt --names v5 H --cache $W/frames
