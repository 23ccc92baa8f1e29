# Summary of the samples of one quantity taken since the last status message.
# n = 0: no sample in that period, and the three figures are NaN.
uint32 n
float64 p50
float64 p99
float64 max
