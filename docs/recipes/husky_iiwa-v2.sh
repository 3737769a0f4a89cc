#!/bin/bash
# How model/weights/husky_iiwa-v2.pt (v2, issue #12; shipped as husky_iiwa.pt until v3) was made:
# every command, in order.
#
#     bash docs/recipes/husky_iiwa-v2.sh WORK_DIR [REAL_DIR]
#
# WORK_DIR receives the rendered data (about 1.2 GB), the mixes and the two runs; REAL_DIR is
# the real recordings (default ../shared/real). Run from the repository root, in the venv.
# On this project's machine (2 vCPU, no GPU) it took about 2 h 15 min: rendering about 35
# minutes, stage 1 40 minutes of training, mining 6 minutes, stage 2 65 minutes. The runs
# checkpoint every 200 iterations; rerunning the script after a stop goes on where it stopped
# (finished steps are skipped, the runs resume).
set -euo pipefail
# glibc keeps big tensors' pages instead of returning them each step (about 30 % faster here)
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
REAL=${2:-../shared/real}
L=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
D=$W/data R=$W/real M=$W/mix S=$W/scores H=$W/heldout
mkdir -p "$D" "$R" "$M" "$S"
synth() { [ -f "$D/$1/meta.json" ] && [ "$(ls "$D/$1/frames" | wc -l)" -ge "$2" ] \
  || robocal synth --out "$D/$1" --frames "$2" --seed "${@:3}" --workers 2; }

# Stage 1: the shipped v1 weights fine-tuned on the arm moving and the lenses varied (synth-2
# rooms: these were rendered before synth-3 existed; synth-3 with --tof basic --people 0 0
# --occluders 0 --shelves 0 0 --carts 0 0 --distance 0.9 4.0 renders them again).
S2="--tof basic --people 0 0 --occluders 0 --shelves 0 0 --carts 0 0 --distance 0.9 4.0"
synth s1_a 1200 11000 --arm random --lut $L --lens-jitter-deg 1 --decoys 0.4 $S2
synth s1_b 1200 11001 --arm random --lut $L --lens-jitter-deg 1 --decoys 0.4 $S2
synth s1_c 1000 11002 --arm random --decoys 0.4 $S2
synth s1_d 1000 11003 --arm random --lut $L --decoys 0.4 $S2
synth s1_neg 1000 11004 --arm random --lut $L --lens-jitter-deg 1 --robot-absent 1 --decoys 0.7 $S2
synth s1_val 200 12000 --arm random --lut $L --lens-jitter-deg 1 --decoys 0.5 $S2
resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
robocal train --data $D/s1_a --data $D/s1_b --data $D/s1_c --data $D/s1_d --data $D/s1_neg \
  --val $D/s1_val --out $W/run1 --config cpu --init model/weights/husky_iiwa-v1.pt \
  --lr 1e-3 --time-budget 40 $(resume $W/run1)

# Stage 2: synth-3 (the time-of-flight model, people, occluders, shelves, carts, 0.8-5 m),
# real backgrounds, and hard negatives mined with stage 1's weights.
[ -d $R/train-negatives ] || robocal composite --real "$REAL" --out $R/train-negatives \
  --split train --kind negatives
[ -d $R/train-composites ] || robocal composite --real "$REAL" --out $R/train-composites \
  --split train --kind composites --per-frame 5 --seed 14000
synth s2_a 1200 13000 --arm random --lut $L --lens-jitter-deg 1 --decoys 0.4
synth s2_b 1200 13001 --arm random --lut $L --lens-jitter-deg 1 --decoys 0.4
synth s2_c 800 13002 --arm random --lens-jitter-deg 1 --decoys 0.4
synth s2_d 800 13003 --arm random --lut $L --decoys 0.4
synth s2_neg 1200 13004 --arm random --lut $L --lens-jitter-deg 1 --robot-absent 1 --decoys 0.7
CK=$W/run1/last.pt
for d in $D/s1_neg $D/s2_a $D/s2_b $D/s2_c $D/s2_d $D/s2_neg \
         $R/train-negatives/tum_fr1_xyz $R/train-negatives/tum_fr1_plant $R/train-negatives/hrt1; do
  n=$(basename "$(dirname "$d")")_$(basename "$d")
  [ -f $S/$n.json ] || robocal mine "$d" --json $S/$n.json --checkpoint $CK
done
mk() { [ -d "$M/$1" ] || robocal mix "${@:2}" --out "$M/$1"; }
for x in a b c d; do
  mk s1_$x $D/s1_$x
  mk s2_$x $D/s2_$x --hard $S/data_s2_$x.json --hard-repeats 3
done
mk s1_neg $D/s1_neg --hard $S/data_s1_neg.json --hard-repeats 3
mk s2_neg $D/s2_neg --hard $S/data_s2_neg.json --hard-repeats 3
for f in tum_fr1_xyz tum_fr1_plant hrt1; do  # each real negative 3 times, a hard one 6 times
  N=$R/train-negatives/$f
  mk neg_$f $N $N $N --hard $S/train-negatives_$f.json --hard-repeats 1
done
for f in tum_fr1_xyz tum_fr1_plant; do
  mk comp_$f $R/train-composites/$f --robot-repeats 3
done
args=()
for m in "$M"/*; do args+=(--data "$m"); done
robocal train "${args[@]}" --val $D/s1_val --out $W/run2 --config cpu --init $CK \
  --lr 5e-4 --time-budget 65 $(resume $W/run2)
robocal export $W/run2/last.pt model/weights/husky_iiwa-v2.pt
