"""Benchmarks: speed, memory, accuracy and label quality (``make bench``); not installed."""
