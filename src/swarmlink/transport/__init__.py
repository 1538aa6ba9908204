"""Transports for robot processes: signed MAVLink 2 frames (see mavlink.py)."""
