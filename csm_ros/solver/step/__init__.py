"""The time step: `simulation` (the facade that bundles one scene), `solver` (the step: control,
graph capture, growth, the report), `pipeline` (which stages a scene needs), `substep` (the
stages of a substep as objects with one interface, in order), `conditional` (device-side
branches), `mirror` (the lagged step report ring), `checkpoint` (device checkpoints for
recovery), `host_threads` (the CPU kernels over every core)."""
