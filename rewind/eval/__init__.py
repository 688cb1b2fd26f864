"""Evaluation: failure-detection baselines, detection and success metrics, reports."""
