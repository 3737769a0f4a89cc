#!/bin/bash
# The fifteenth session's candidates R and R2 (issue #12; docs/model-card.md, "Tried: the
# first head trained on views that look down"; the rule and its outcome:
# docs/eval/rule-look-down-fifteenth-session.md).
#
#     bash docs/recipes/candidate-r-look-down-heads.sh WORK_DIR
#
# J's recipe (docs/recipes/candidate-jkl-augmented-heads.sh) on candidate H's crops plus the
# crops of 2,800 new training frames in which the headset looks down at the floor near the
# robot (`synth --look-down`), so that the image's edges cut the robot from above, as in
# most composites of real recordings. R counts the new crops once, R2 twice. It needs the
# crops and the first-stage / version-3-head files of candidate I's recipe
# (docs/recipes/candidate-i-heading-bins.sh). On this project's machine (2 vCPU, no GPU):
# rendering about 5 minutes, cropping about 10, the two heads 40 minutes side by side on
# one thread each. Run it with the project's virtual environment active (robocal, python).
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=17179869184
W=${1:?WORK_DIR}
C="$W/crops-h" F="$W/v5-first-stage.pt" V3="$W/v3-head-on-v5.pt" D="$W/data" CL="$W/crops-ld"
[ -d "$C" ] && [ -f "$F" ] && [ -f "$V3" ] || { echo "run docs/recipes/candidate-i-heading-bins.sh $W first"; exit 2; }
mkdir -p "$D"
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT  # a failed step stops its background twin

# A Kinect v1-like field of view (62 x 49 deg, the composites' real sensor) at the long-throw
# preset's 320 x 288 pixels: a pinhole LUT.
K="$W/kinect_fov_320x288.npy"
[ -f "$K" ] || python - "$K" <<'EOF'
import sys
import numpy as np
from robocal.geometry.sensors import lut_from_intrinsics
# TUM fr1's fx = fy = 525, cx 319.5, cy 239.5 at 640 x 480: the same angles at 320 x 288.
fx, fy = 160 / (319.5 / 525.0), 144 / (239.5 / 525.0)
np.save(sys.argv[1], lut_from_intrinsics(320, 288, fx, fy, 159.5, 143.5))
EOF
L=model/lenses/hl2_longthrow_uv2xy_hl2ss.npy
LD=(--look-down 0.85 --look-down-pitch 30 65 --look-down-yaw 45 --distance 0.8 3.0 --arm random
    --crowded 0.2 --decoys 0.3 --lens-jitter-deg 1)
s() { [ -f "$1/meta.json" ] || robocal synth --out "$@" --workers 2; }
s "$D/ld_a" --frames 1600 --seed 17600 --lut "$K" "${LD[@]}"
s "$D/ld_b" --frames 1200 --seed 17601 --lut "$L" "${LD[@]}"

# Crops of version 5's first-stage proposals and jittered true boxes, as candidate H's.
crops() { robocal crops "$@" --checkpoint model/weights/husky_iiwa-v5.pt --out "$CL" \
  --jitter-boxes 3 --any-yaw 0.3 --seed 5 --points 2048; }
OMP_NUM_THREADS=1 crops "$D/ld_a" &
a=$!
OMP_NUM_THREADS=1 crops "$D/ld_b"
wait $a

train_head() {  # NAME CROPS...
  local name=$1; shift
  robocal train-roi "$@" --checkpoint "$F" --out "$W/run_$name" --groups 64 --heading-bins 12 \
    --points 512 --resample-points --mirror 0.5 --time-budget 40 --threads 1
  robocal export "$W/run_$name/best.pt" "$W/$name.pt" --then "$V3" --roi-heading-score 1
}
train_head r "$C" "$CL" &
r=$!
train_head r2 "$C" "$CL" "$CL"  # the look-down crops counted twice (their validation crops too)
wait $r  # a failure in the background run fails the recipe (a bare wait returns 0)

# Candidates S and S2 (the rule's amendment): R's and R2's first heads alone, without
# version 3's head after them; nothing retrained.
robocal export "$W/run_r/best.pt" "$W/s_r.pt" --roi-heading-score 1
robocal export "$W/run_r2/best.pt" "$W/s_r2.pt" --roi-heading-score 1
