"""The time step: `simulation` (the facade that bundles one scene), `solver` (the substep loop),
`pipeline` (which stages a scene needs), `conditional` (device-side branches), `mirror` (the
lagged step report ring), `host_threads` (the CPU kernels over every core)."""
