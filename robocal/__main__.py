"""``python -m robocal``: the same command as ``robocal``."""

from robocal.cli import main

main()
