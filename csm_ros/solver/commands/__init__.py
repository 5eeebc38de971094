"""Commands between steps: `control` (the queued, thread-safe inbox of impulses, projectiles,
planes, grips) and `interactions` (the interaction objects and their device tables)."""
