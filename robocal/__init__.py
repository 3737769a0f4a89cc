"""robocal: marker-less AR headset to mobile robot calibration from depth data.

One import root: ``robocal.wire`` (the protocol's messages and codecs) and
``robocal.geometry`` (transforms, the upright frame, sensors, boxes) below everything;
``robocal.model`` (detector, data, training), ``robocal.server``, ``robocal.client_sim``
(simulated headset, load tests, demo) and ``robocal.labeler`` above them; ``robocal.cli``
the ``robocal`` command.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    # The one version: pyproject.toml's, as installed.
    __version__ = version("robocal")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
