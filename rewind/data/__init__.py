"""Datasets: typed episodes and the LeRobot v3.0 reader/writer."""
