"""The node's simulation thread without ROS: `runner` (the thread, its inbox of parameter
changes, commands and requests, pacing, recoveries), `snapshot` (the frozen per-step state other
threads read), `intake` (command rate limits and counts), `arrivals` (step reports until their results reach the host), `pacing` (real-time pacing and rate
statistics). `csm_ros.ros.node` wraps it in ROS."""
