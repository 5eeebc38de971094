"""csm_bench: speed, scale, pruning and node end-to-end benchmarks (console script ``csm_bench``).

Modules by concern: `timing` (device synchronisation, percentiles), `provenance` (device, Warp
version, commit, date and command line of a run), `report` (tables and JSON), `scene_source`
(scene names, files and ``ref:`` reference scenes), `synthetic` (lattice bodies of N
particles), `speed` (per-step timing and per-stage breakdown, cpu/cuda comparison),
`scale` (size sweep and cost-growth fit), `reference` (the reference scene files),
`pruning` ("only what the scene needs" savings), `node_e2e` (the real ROS node with one
subscriber; the only module here that imports ROS, lazily) and `cli` (argparse subcommands).
Results of this machine are recorded in ``benchmarks/RESULTS.md``.
"""
