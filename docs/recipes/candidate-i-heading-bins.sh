#!/bin/bash
# Candidate I (issue #12, eleventh session; docs/model-card.md, "Tried: the heads' heading
# as classes"): version 5's first stage, frozen, under a new first head whose heading
# correction is classified into 12 bins plus a residual (versions 3 to 5 regress the vector
# (cos d, sin d)), then version 3's head second, as in version 5. Control I0: the same head
# with the regressed heading, the same crops and time; it tells what the bins did.
#
#     bash docs/recipes/candidate-i-heading-bins.sh WORK_DIR
#
# It reuses candidate H's crops (docs/recipes/candidate-h-dense-heads.sh: 39,460 crops of
# 2,048 points of version 5's proposals and jittered true boxes, seeds 17000-17101) and
# trains on the first 512 of each crop's points (`--points 512`: what a 512-point crop
# would have drawn). On this project's machine (2 vCPU, no GPU): the two heads 45 minutes
# side by side on one thread each; judging about 40 minutes.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C=$W/crops-h V5=model/weights/husky_iiwa-v5.pt  # version 5 (shipped as husky_iiwa.pt until version 6)
[ -d "$C" ] || bash docs/recipes/candidate-h-dense-heads.sh "$W"   # its crops (and H)
[ -f $W/v5-first-stage.pt ] || robocal export $V5 $W/v5-first-stage.pt --no-heads
[ -f $W/v3-head-on-v5.pt ] || robocal export $W/v5-first-stage.pt $W/v3-head-on-v5.pt \
  --heads-from model/weights/husky_iiwa-v3.pt

robocal train-roi $C --checkpoint $W/v5-first-stage.pt --out $W/run_bins --groups 64 \
  --heading-bins 12 --points 512 --time-budget 45 --threads 1 &
robocal train-roi $C --checkpoint $W/v5-first-stage.pt --out $W/run_direct --groups 64 \
  --points 512 --time-budget 45 --threads 1
wait
robocal export $W/run_bins/best.pt $W/candidate-i.pt --then $W/v3-head-on-v5.pt
robocal export $W/run_direct/best.pt $W/control-i0.pt --then $W/v3-head-on-v5.pt

# Judged on both held-out draws and the 10-placement composites (paired bootstrap by scene
# against version 5), then the rest of the rule on the held-out sets.
for c in candidate-i:I control-i0:I0; do
  ck=$W/${c%%:*}.pt name=${c##*:}
  python benchmarks/compare_ap.py --sets docs/eval/heldout-sets-two-draws.json \
    --set "randomised held-out: synth-3, 4 lenses (seeds 9701-9704)" \
    --set "composited real backgrounds (held-out frames, seed 9705)" \
    --set "randomised held-out, fresh draw: synth-3, 4 lenses (seeds 9801-9804)" \
    --set "composited real backgrounds, fresh draw (held-out frames, seed 9805)" \
    --checkpoint $V5 --checkpoint $ck --names v5 $name --cache $W/frames \
    --json $W/cmp-$name-both.json
  python benchmarks/compare_ap.py --sets docs/eval/heldout-sets-fresh.json \
    --set "composited real backgrounds, 10 placements per held-out frame (seed 9905)" \
    --checkpoint $V5 --checkpoint $ck --names v5 $name --cache $W/frames \
    --json $W/cmp-$name-comp10.json
done
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/candidate-i.pt \
  --names "candidate I" --json $W/candidate-i-heldout.json
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets-fresh.json \
  --checkpoint $W/candidate-i.pt --names "candidate I" --json $W/candidate-i-fresh.json

# A held-out draw as the fresh one: draw DIR SEED [SEED10] means the randomised sets
# SEED1-SEED4, the composites 3 a frame SEED5 and 10 a frame SEED10, by default
# 99${SEED:2}5 (981 -> 9811-9815, 9915). Every 99x5 seed was used by the twelfth draw, so
# the thirteenth and fourteenth (963, 964) give SEED10 as SEED6: draw DIR 963 9636.
L=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
s() { [ -f "$1/meta.json" ] || robocal synth --out "$@" --workers 2; }
draw() {
  local T=$1 S=$2 S10=${3:-99${2:2}5}
  s $T/r_real --frames 200 --seed ${S}1 --arm random --lut $L
  s $T/r_jit1 --frames 200 --seed ${S}2 --arm random --lut $L --lens-jitter-deg 1
  s $T/r_jit2 --frames 200 --seed ${S}3 --arm random --lens-jitter-deg 1
  s $T/r_nom --frames 100 --seed ${S}4 --arm random
  [ -d $T/composites ] || robocal composite --out $T/composites --split heldout \
    --kind composites --per-frame 3 --seed ${S}5
  [ -d $T/comp10 ] || robocal composite --out $T/comp10 --split heldout \
    --kind composites --per-frame 10 --seed $S10
}
# judge SETS_JSON ORDINAL SEED A B NAME_A NAME_B OUT [SEED10]: A against B on that draw's
# issue's set (randomised and 3-a-frame composites pooled) and on its 10-a-frame composites
# (SEED10 as draw's: by default 99${SEED:2}5; judge ... thirteenth 963 ... OUT 9636).
judge() {
  local S10=${9:-99${3:2}5}
  python benchmarks/compare_ap.py --sets $1 \
    --set "randomised held-out, $2 draw: synth-3, 4 lenses (seeds ${3}1-${3}4)" \
    --set "composited real backgrounds, $2 draw (held-out frames, seed ${3}5)" \
    --checkpoint $4 --checkpoint $5 --names $6 $7 --cache $W/frames --json $8.json
  python benchmarks/compare_ap.py --sets $1 \
    --set "composited real backgrounds, 10 placements per held-out frame, $2 draw (seed $S10)" \
    --checkpoint $4 --checkpoint $5 --names $6 $7 --cache $W/frames --json $8-comp10.json
}

# A third held-out draw, rendered after version 6 was shipped and read by nothing before
# (paths in docs/eval/heldout-sets-third-draw.json; /tmp/v11/draw3 here). Version 5 against
# version 6 on it: docs/model-card.md, "Version 6".
draw $W/draw3 981
judge docs/eval/heldout-sets-third-draw.json third 981 $V5 model/weights/husky_iiwa-v6.pt \
  v5 v6 $W/cmp-third

# Version 7: version 6 (candidate I, model/weights/husky_iiwa-v6.pt) with its heading
# certainty in the score. Selected on composites of the training split (seed 17200) and a
# synthetic set (17201): power 0 / 1 / 2 / 4 -> composites 0.473 / 0.495 / 0.489 / 0.486.
# Judged on a fourth held-out draw (docs/eval/heldout-sets-fourth-draw.json).
robocal export model/weights/husky_iiwa-v6.pt $W/v7.pt --roi-heading-score 1
draw $W/draw4 982
judge docs/eval/heldout-sets-fourth-draw.json fourth 982 model/weights/husky_iiwa-v6.pt \
  $W/v7.pt v6 v7 $W/cmp-fourth
python benchmarks/eval_heldout.py --sets docs/eval/heldout-sets.json --checkpoint $W/v7.pt \
  --names v7 --json $W/v7-heldout.json
