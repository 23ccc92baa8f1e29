"""corr_transfer: cross-robot skill transfer by correspondence learning (Aktas et al., RA-L 2024).

Importing it changes nothing in the process: the console scripts pin the CPU kernels
(corr_transfer.entry_points, corr_transfer.kernels) before numpy or torch load.
"""
