"""corr_transfer: cross-robot skill transfer by correspondence learning (Aktas et al., RA-L 2024)."""

from corr_transfer.kernels import pin_cpu_kernels

# Before numpy or torch load: the same kernels, hence the same figures, on every AVX2 machine.
pin_cpu_kernels()
