# transfer_node's status: what it holds and how far behind it runs (the typed twin of the JSON
# record on ~/status).

# stamp: when the status was taken (the node's clock).
std_msgs/Header header
# Lifecycle state label (unconfigured, inactive, active, finalized); empty for a node without one.
string state

bool model_loaded
# The `model` parameter (several files, comma-separated: their average).
string model
string source
bool online
# Why the node cannot condition now (no model, unknown source, ...); empty when it can.
string error

# Observations of the source since the last reset, and the buffer that holds them.
uint32 held
uint32 buffer_capacity
# How often the full buffer dropped every second observation since the last reset.
uint64 decimations
# Since the node started: observations taken in, and messages skipped as unusable.
uint64 received
uint64 skipped
# The reason the last message was skipped; empty when none was.
string last_skip
# Publishers of the source's state topic matched now (0: nothing this node would hear).
uint32 source_publishers
# Depth of the source subscription's queue (messages that may wait while the node conditions).
uint32 queue_depth

# Conditionings since the node started, and the last one's duration and time (NaN / zero before any).
uint64 conditionings
float64 last_condition_ms
builtin_interfaces/Time last_condition_stamp

# Since the last status: receive lag, the node's clock minus the message stamp (s) ...
Percentiles lag_s
# ... and the time one conditioning took, observations in to trajectories published (ms).
Percentiles condition_ms
