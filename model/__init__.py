"""The detector side of robocal: data, the network, training and evaluation.

Inference (what the server loads; no training, plotting or rendering imports):
    pointops.py    FPS, ball query, grouping, interpolation (numba on the CPU, torch on a GPU)
    votenet.py     VoteNetConfig and the network: backbone, voting, proposals, decoding, loss
    checkpoint.py  the checkpoint format: save, load (UsageError for a bad file), export
    detector.py    Detector: upright clouds in, scored boxes and base poses out
    profiles.py    robot profiles: the robot's parts and its box in the base frame
Data and training:
    dataset.py     the dataset format: DepthFrame, Label, Dataset.sample (upright points, boxes)
    augment.py     subsampling and training augmentations
    synth.py       synthetic HoloLens depth rendered with pybullet
    train.py       TrainConfig, the schedule and the training loop
    plot.py        loss.png
    evaluate.py    detection metrics over a labelled dataset
    mining.py      hard-negative mining and training mixes

Nothing heavy is imported here: the client extra, which has no torch, imports robocal.model's
submodules that need none (dataset, profiles).
"""

import os

# Before torch is first imported anywhere in the process: torch's and numba's OpenMP runtimes
# share the same few cores, and idle OpenMP threads that spin (the default) starve the busy
# ones; passive waiting measured 5-10x faster training steps on 2 cores. Every module of
# robocal.model runs this first, as the package is imported before any of them.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
