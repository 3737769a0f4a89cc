"""Geometry below everything: rigid transforms, the upright frame, sensors, oriented boxes.

transforms.py  4x4 rigid transforms ``T_a_b`` (ROBOT.md), yaw, wrapping
upright.py     the gravity-aligned frame detection runs in, and the map between it and world
sensors.py     sensor LUTs, presets, depth to points
boxes.py       oriented robot boxes, 3D IoU, NMS

numpy only: every other part of robocal imports these, and these import nothing of robocal's.
"""
