"""Imported first by every benchmark: pins the CPU kernels before numpy and torch load, as the
console scripts do (corr_transfer/entry_points.py), so a benchmark measures what users run."""

from corr_transfer.kernels import pin_cpu_kernels

pin_cpu_kernels()
