"""Runnable speed figures (``python -m benchmarks.<name>``), each against baselines run in the same process."""
