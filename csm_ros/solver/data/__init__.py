"""Static model and dynamic state: `model` (scene arrays and capacities on a device), `state`
(positions, velocities, the topology), `materials` (per-body material rows), `precision` (float32 /
float64 kernel builds)."""
