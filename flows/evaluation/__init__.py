"""The simulated evaluation harness: config, the memory it needs (built through the flows), the grid
of views x objects x trials x controllers, single-episode anchoring, and the report. It sits in flows/
because preparing the memory runs the pipeline; the simulation itself is in sim/, the controllers in
runtime/."""
