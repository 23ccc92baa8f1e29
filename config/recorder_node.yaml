# recorder_node parameters: one MCAP bag per ~/start .. ~/stop
recorder_node:
  ros__parameters:
    robots: robots_c.yaml     # robot-set file (a bare name is looked up in the package's config/)
    output: demonstrations    # folder for the bags
    task: ""                  # label stored as corr_transfer.task (pairs robots recorded apart)
    record: ""                # comma-separated robot names to record; empty: all of the set
    prefix: ""                # bag name prefix; empty: the task label, or "demo"
    depth: 1000               # subscription queue depth
    stop_grace: 3.5           # ~/stop: quiet seconds after which a topic counts as complete (> DDS heartbeat, 3 s)
    stop_timeout: 5.0         # ~/stop: most seconds to wait for messages sent before the request
    match_timeout: 2.0        # ~/start: most seconds to wait for publishers on the graph to match
