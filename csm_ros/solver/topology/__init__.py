"""Topology and fracture: `topology` (clusters, memberships, rest data), `clustering` (building
clusters from particles), `fracture` (the device fracture stage), `splitting` (cluster splits and
outlier clones), `fragments` (connected pieces), `topology_arrays` (the host mirror of the topology)."""
