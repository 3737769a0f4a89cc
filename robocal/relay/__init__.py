"""The relay: a HoloLens 2 (hl2ss) and a robot on one side, the robocal server on the other.

``robot``: the robot-side interface (RobotLink) and the headset clock; ``hl2ss``: the hl2ss
client for RM depth long throw; ``standin``: a HoloLens stand-in speaking the same format;
``relay``: the loop between them; ``ros1``: ROS 1 RobotLink.
"""
