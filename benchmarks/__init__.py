"""Benchmarks: heavy measurements run as ``python -m benchmarks.<name>``, writing results/<name>.json."""
