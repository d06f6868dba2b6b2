"""A synthetic operator speaking the real protocols (demo, tests, benchmarks) and its hand."""
