"""The simulator's own policies, by name and the module that registers each (imported on first lookup)."""

BUILTIN_POLICIES = {"expert": "sim.evaluate", "random": "sim.evaluate", "explore": "sim.evaluate"}
