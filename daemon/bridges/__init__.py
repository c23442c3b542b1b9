"""Bridges: one daemon's stream for OpenIGTLink and ROS 2 consumers."""
