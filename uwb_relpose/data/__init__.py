"""Recorded sessions (CSV files, rosbag2) and the range simulator."""
