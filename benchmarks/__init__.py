"""Offline benchmarks of the fusion profiles on public datasets (not run by the tests).

Each module is a script: ``python -m benchmarks.<name> ...``; results are JSON lines on
stdout. Benchmark-only dependencies (h5py, vqf) are imported inside ``main()``.
"""
