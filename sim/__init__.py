"""The simulated Franka Panda: scene, reach and push tasks, trial conditions, rollout, demo writers,
recording. Calls point downward only: sim uses runtime (controllers, by duck type) and schemas, never
flows; tensorflow-datasets only in the demo writers (sim/demos.py)."""
